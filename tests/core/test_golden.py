"""Golden images of tiny scenes: catch any change in what the tracer computes.

Rewrite them after an intended change with

    TORCHPT_UPDATE_GOLDEN=1 pytest tests/core/test_golden.py

The random streams are counter-based, so a CPU render is reproducible to float
rounding; the tolerance covers summation-order differences between accelerators.
"""

import os
from pathlib import Path

import numpy as np
import pytest

import torchpt
from torchpt.config import RenderSettings
from torchpt.io.images import read_image, write_image

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden"
CASES = {
    "cornell_nee": ("cornell", "nee"),
    "cornell_naive": ("cornell", "naive"),
    "cornell-spheres_nee": ("cornell-spheres", "nee"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_golden_image(case):
    scene_name, integrator = CASES[case]
    scene = torchpt.load_scene(scene_name)
    scene.camera.width = scene.camera.height = 24
    r = torchpt.render(scene, spp=8, seed=1, settings=RenderSettings(integrator=integrator, max_depth=5))
    img = r.color.numpy()
    path = GOLDEN / f"{case}.exr"
    if os.environ.get("TORCHPT_UPDATE_GOLDEN"):
        GOLDEN.mkdir(parents=True, exist_ok=True)
        write_image(path, img)
        pytest.skip(f"rewrote {path}")
    ref = read_image(path)
    assert img.shape == ref.shape
    # Same paths up to rounding: a few pixels may take another branch at a near-tie.
    close = np.isclose(img, ref, rtol=1e-3, atol=1e-4).all(-1)
    assert close.mean() > 0.99, f"{(~close).sum()} pixels differ"
    assert abs(img.mean() - ref.mean()) < 0.01 * ref.mean()
