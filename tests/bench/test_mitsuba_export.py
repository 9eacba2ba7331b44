"""The torchpt -> Mitsuba converter. The description is tested without Mitsuba; the
render checks need ``mitsuba`` (torchpt[compare]) and skip without it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torchpt.bench import mitsuba_export as X
from torchpt.bench.error import prepare_scene


class TestDescribe:
    def test_cornell(self):
        scene = prepare_scene("cornell-spheres", (8, 6))
        d = X.describe(scene)
        meshes = [s for s in d["shapes"] if s["kind"] == "mesh"]
        spheres = [s for s in d["shapes"] if s["kind"] == "sphere"]
        assert len(meshes) == len(scene.objects) and len(spheres) == 2
        assert sum(len(m["faces"]) for m in meshes) == len(scene.triangles)
        assert all(s["radius"] == pytest.approx(1.5) for s in spheres)
        assert d["camera"]["fov_y"] == 90.0 and (d["camera"]["width"], d["camera"]["height"]) == (8, 6)
        assert d["max_depth"] == scene.max_depth
        kinds = {m["type"] for m in d["materials"]}
        assert kinds == {"emitter", "diffuse", "mirror", "dielectric"}
        assert any("one-sided" in n for n in d["notes"])

    def test_similarity_scale(self):
        c, s = math.cos(0.3), math.sin(0.3)
        rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        assert X.similarity_scale(2.5 * rot) == pytest.approx(2.5)
        assert X.similarity_scale(np.diag([1.0, 2.0, 1.0])) is None

    def test_ellipsoid_tessellation(self):
        tw = np.array([[2.0, 0, 0, 1], [0, 0.5, 0, 2], [0, 0, 1.0, 3]])
        t = X.tessellate_ellipsoid(tw, 16, 32)
        a, b = tw[:, :3], tw[:, 3]
        local = (t["vertices"] - b) @ np.linalg.inv(a).T
        assert np.allclose(np.linalg.norm(local, axis=1), 0.5)
        tri = t["vertices"][t["faces"]]
        gn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nondeg = np.linalg.norm(gn, axis=1) > 1e-12
        assert (np.sum(gn * (tri.mean(1) - b), axis=1)[nondeg] > 0).all()  # outward winding
        assert (np.sum(t["normals"] * (t["vertices"] - b), axis=1) > 0).all()

    def test_mixture_maps_to_nested_blend(self):
        m = {"type": "mixture", "color": [0.5] * 3, "specular_color": [1.0] * 3, "ior": 1.5,
             "p_reflect": 0.2, "p_refract": 0.3}
        b = X.bsdf_dict(m)
        assert b["type"] == "blendbsdf" and b["weight"] == pytest.approx(0.5)
        assert b["bsdf_1"]["type"] == "blendbsdf" and b["bsdf_1"]["weight"] == pytest.approx(0.6)
        assert b["bsdf_0"]["type"] == "twosided"


def _mitsuba():
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    return mi


class TestWithMitsuba:
    def test_depth_one_is_emitters_only(self):
        _mitsuba()
        from torchpt.api import render
        from torchpt.config import RenderSettings

        scene = prepare_scene("cornell", (12, 12))
        ms = X.load_mitsuba_scene(scene, spp=256, max_depth=1)
        img = X.render_mitsuba(ms, 256)
        ours = render(scene, spp=64, seed=0, device="cpu", settings=RenderSettings(max_depth=1)).color.numpy()
        # Only the light (radiance 5) is visible at depth 1: the same pixels, nothing else lit.
        assert img.max() <= 5.0 + 1e-4 and ours.max() <= 5.0 + 1e-4
        assert ((img > 0).any(-1) == (ours > 0).any(-1)).mean() > 0.95
        assert img.mean() == pytest.approx(ours.mean(), rel=0.1)

    def test_orientation_and_mean(self):
        _mitsuba()
        from torchpt.api import render
        from torchpt.config import RenderSettings

        scene = prepare_scene("cornell", (12, 12))
        img = X.render_mitsuba(X.load_mitsuba_scene(scene, spp=128, max_depth=4), 128)
        ours = render(scene, spp=32, seed=0, device="cpu", settings=RenderSettings(max_depth=4)).color.double().numpy()
        # The red wall is on the left (column 0) in both, the green on the right.
        for im in (img, ours):
            assert im[:, :3, 0].mean() > im[:, :3, 1].mean() and im[:, -3:, 1].mean() > im[:, -3:, 0].mean()
        assert ours.mean() == pytest.approx(img.mean(), rel=0.08)
