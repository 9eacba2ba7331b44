#!/usr/bin/env python
"""Re-render the README's pictures: the built-in Cornell box, its G-buffer views, the
denoised low-spp render next to the noisy one, and the learned À-Trous beside the default
filter (noisy | À-Trous | learned | reference).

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
        learned_strip(tmp, images / "learned_denoiser.png", args.device)
    print(f"wrote {images}/cornell.png, cornell_gbuffer.png, cornell_spheres_denoise.png, learned_denoiser.png")


def learned_strip(tmp: str, path: Path, device: str) -> None:
    """cornell-spheres at 4 spp, 128²: noisy | À-Trous defaults | learned À-Trous | 256 spp."""
    common = ["--resolution", "128x128", "--device", device]
    torchpt("render", "cornell-spheres", "--spp", "4", "--out", tmp, "--name", "noisy", "--denoise", *common)
    exr = {k: str(Path(tmp) / f"noisy.{k}.exr") for k in ("normal", "position", "albedo")}
    subprocess.run([sys.executable, "-m", "torchpt", "denoise", str(Path(tmp) / "noisy.exr"), "--normal",
                    exr["normal"], "--position", exr["position"], "--albedo", exr["albedo"], "--model", "learned",
                    "--out", str(Path(tmp) / "learned.exr")], check=True, cwd=ROOT)
    torchpt("render", "cornell-spheres", "--spp", "256", "--out", tmp, "--name", "reference", "--no-aovs", *common)
    panels = [read_image(Path(tmp) / f"{n}.png")[..., :3] for n in ("noisy", "noisy.denoised", "learned", "reference")]
    gap = np.ones((panels[0].shape[0], 4, 3), np.float32)
    write_image(path, np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1))


if __name__ == "__main__":
    main()
