#!/usr/bin/env python
"""Re-render the README's pictures: the built-in Cornell box, its G-buffer views, and the
denoised low-spp render next to the noisy one.

    python scripts/make_readme_images.py [--device cuda]

Run from a checkout with torchpt installed (``pip install -e .``); the images are
written to the checkout's docs/images.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from torchpt.io.images import read_image, write_image

ROOT = Path(__file__).resolve().parents[1]


def torchpt(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "torchpt", *args, "--no-progress"], check=True, cwd=ROOT)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="auto")
    args = ap.parse_args()
    images = ROOT / "docs" / "images"
    with tempfile.TemporaryDirectory() as tmp:
        torchpt("render", "cornell", "--spp", "128", "--out", tmp, "--device", args.device)
        write_image(images / "cornell.png", read_image(Path(tmp) / "cornell.png"))
        views = [read_image(Path(tmp) / f"cornell.{a}.png") for a in ("albedo", "normal", "position", "depth", "material")]
        gap = np.zeros((views[0].shape[0], 6, 3), np.float32)
        strip = np.concatenate([x for v in views for x in (v[..., :3], gap)][:-1], axis=1)
        write_image(images / "cornell_gbuffer.png", strip)
        torchpt("render", "cornell-spheres", "--spp", "8", "--out", tmp, "--device", args.device, "--denoise",
                "--no-aovs")
        pair = [read_image(Path(tmp) / f"cornell-spheres{s}.png")[..., :3] for s in ("", ".denoised")]
        write_image(images / "cornell_spheres_denoise.png", np.concatenate([pair[0], gap, pair[1]], axis=1))
    print(f"wrote {images}/cornell.png, cornell_gbuffer.png, cornell_spheres_denoise.png")


if __name__ == "__main__":
    main()
