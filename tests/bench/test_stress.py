"""Numerical stress properties at small size (the benchmark reports full-size figures)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchpt.bench import stress as S
from torchpt.bench.error import get_atrous, prepare_scene
from torchpt.config import RenderSettings


@pytest.fixture(scope="module")
def small_scene():
    return prepare_scene("cornell-spheres", (12, 12))


def test_transform_scene_maps_geometry_and_camera(small_scene):
    t = S.transform_scene(small_scene, 1e3, 1e4)
    v0, v1 = small_scene.triangles.vertices.double(), t.triangles.vertices.double()
    assert torch.allclose(v1, v0 * 1e3 + 1e4, rtol=1e-6)
    assert t.camera.eye == pytest.approx(tuple(e * 1e3 + 1e4 for e in small_scene.camera.eye))
    tw = t.spheres.to_world.double()
    full = torch.cat([tw, torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(len(tw), 1, 4)], 1)
    inv = torch.cat([t.spheres.to_object.double(), full[:, 3:]], 1)
    assert torch.allclose(full @ inv, torch.eye(4, dtype=torch.float64).expand_as(full), atol=2e-3)  # float32 storage


def test_block_z():
    a = np.ones((8, 8, 3))
    v = np.full((8, 8, 3), 0.001)
    z = S.block_z(a, a, v, v, 4)
    assert z["blocks"] == 12 and z["max_abs_z"] == 0
    assert S.block_z(a * 1.1, a, v, v, 4)["max_abs_z"] > 3


# These two float32 NEE cases once lost ~13% of the light: an absolute spawn offset
# thicker than the walls at scale 1e-3, and 256-ulp offsets at 1e4 from the origin.
SCALE_CASES = [
    pytest.param("nee", "float32", 1e-3, 0.0),
    pytest.param("nee", "float32", 1e3, 0.0),
    pytest.param("nee", "float32", 1e4, 0.0),
    pytest.param("nee", "float32", 1.0, 1e4),
    pytest.param("naive", "float32", 1e-3, 0.0),
    pytest.param("naive", "float32", 1.0, 1e4),
    pytest.param("nee", "float64", 1e-3, 0.0),
    pytest.param("nee", "float64", 1.0, 1e4),
]


@pytest.mark.parametrize("integrator,dtype,scale,translate", SCALE_CASES)
def test_scale_invariance_small(small_scene, integrator, dtype, scale, translate):
    rows = S.scale_invariance(small_scene, 4, "cpu", cases=[(scale, translate)],
                              settings=RenderSettings(max_depth=2, integrator=integrator, dtype=dtype), block=6)
    r = rows[0]
    assert r["nonfinite"] == 0
    # Depth 2 (direct light) keeps NEE's noise low, so a lighting bias stands out; the
    # z-scores use independent-noise variances, conservative for these same-seed images.
    assert r["max_abs_z"] < 3.0, r  # no block outside the noise: no acne, no leaks


def test_float32_vs_float64(small_scene):
    p = S.precision(small_scene, 4, "cpu", settings=RenderSettings(max_depth=4))
    assert p["nonfinite"] == 0 and p["mean_abs_diff"] < 0.2 * p["mean_f64"]


def test_grazing_and_degenerate_are_finite():
    with pytest.warns(UserWarning):  # the zero-area emitter triangle is dropped from light sampling
        rows = S.nonfinite_scenes(8, 2, "cpu", max_depth=4)
    assert {r["scene"] for r in rows} == {"grazing", "degenerate"}
    for r in rows:
        assert r["nonfinite_paths"] == 0 and r["nonfinite_pixels"] == 0, r


def test_denoiser_half_precision():
    if get_atrous() is None:
        pytest.skip("torchpt.denoise.atrous is not available")
    d = S.denoise_precision(prepare_scene("cornell", (12, 12)), 2, "cpu")
    for k in ("fp16", "bf16"):
        if d.get(f"psnr_{k}") is not None:
            assert d[f"psnr_{k}"] > 30.0, d


def test_far_from_origin_with_deep_specular_paths(small_scene):
    # Mirror and glass spheres 1e4 from the origin: the recentred sphere transforms must be
    # inverted afresh, or their stale float32 inverses cause self-intersections (~6% dark).
    rows = S.scale_invariance(small_scene, 8, "cpu", cases=[(1.0, 1e4)],
                              settings=RenderSettings(max_depth=6), block=6)
    assert abs(rows[0]["mean_ratio"] - 1.0) < 0.01 and rows[0]["max_abs_z"] < 3.0, rows[0]
