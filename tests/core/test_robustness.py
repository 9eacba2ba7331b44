"""Spawn offsets, camera framing, and the skip-what-isn't-needed contract."""


import pytest
import torch

import torchpt
from torchpt.camera import generate_rays
from torchpt.config import RenderSettings
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.surface import SurfaceEvaluator
from torchpt.geometry.transforms import trs
from torchpt.rays import offset_origin
from torchpt.sampling import SampleStream, cosine_hemisphere, orthonormal_basis
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder
from scenes_for_tests import cornell


# A 1e-3 object 1e4 from the origin is not representable in float32 (ulp ~ 1e-3 there).
@pytest.mark.parametrize("scale,shift", [(1e-3, 0.0), (1.0, 0.0), (1e3, 0.0), (1e4, 0.0), (1.0, 1e4), (10.0, 1e4)])
def test_spawned_rays_never_self_intersect(scale, shift):
    """Rays leaving a surface at any scale, far from the origin too, never re-hit it (no acne)."""
    b = SceneBuilder()
    m = b.add_material("diffuse")
    b.add_cube(trs((shift, shift, shift), (10, 20, 30), (scale, scale, scale)), m)
    b.add_sphere(trs((shift + 2 * scale, shift, shift), (0, 0, 0), (scale, 2 * scale, scale)), m)
    scene = b.build()
    acc, surf_eval = BruteForce.from_scene(scene), SurfaceEvaluator(scene)
    g = torch.Generator().manual_seed(0)
    n = 4000
    target = torch.tensor([shift, shift, shift]) + torch.tensor([1.0, 0, 0]) * scale * torch.randint(0, 2, (n, 1),
                                                                                                  generator=g) * 2
    origin = target + torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * 5 * scale
    direction = torch.nn.functional.normalize(target + (torch.rand(n, 3, generator=g) - 0.5) * 0.5 * scale - origin,
                                              dim=-1)
    hit = acc.closest_hit(origin, direction)
    ok = hit.prim >= 0
    surf = surf_eval(origin[ok], direction[ok], hit.select(ok))
    ng = surf.geo_normal * torch.where(surf.front_face, 1.0, -1.0)[:, None]  # towards the incoming side
    s, t = orthonormal_basis(ng)
    local = cosine_hemisphere(torch.rand(int(ok.sum()), 2, generator=g))
    wo = local[:, :1] * s + local[:, 1:2] * t + local[:, 2:] * ng
    again = acc.closest_hit(offset_origin(surf.position, ng), wo)
    # Convex shapes: a ray leaving outward can only hit the *other* object.
    same = again.prim == hit.prim[ok]
    assert int(same.sum()) == 0
    # Refracted rays (into the surface) must hit the same object from inside, never miss it.
    inward = acc.closest_hit(offset_origin(surf.position, -ng), -wo)
    assert bool((inward.prim >= 0).all())


def test_pinhole_fovy_framing():
    cam = Camera(eye=(0, 0, 0), lookat=(0, 0, -1), up=(0, 1, 0), fov_y=90, width=4, height=2)
    pixel = torch.arange(8)
    o, d = generate_rays(cam, pixel, SampleStream(0, pixel, pixel), antialias=False)
    # Pixel (row 0, col 0): centre at x = -1.5/2*2*aspect... = screen (-0.75*2, 0.5) for tan = 1.
    expected = torch.nn.functional.normalize(torch.tensor([-1.5, 0.5, -1.0]), dim=0)
    assert torch.allclose(d[0], expected, atol=1e-6)
    assert d[3, 0] > 0 and d[4, 1] < 0  # column 3 is right, row 1 is below


def test_thin_lens_focuses_on_the_focal_plane():
    cam = Camera(eye=(0, 0, 0), lookat=(0, 0, -1), up=(0, 1, 0), fov_y=40, width=8, height=8, aperture=0.3,
                 focal_distance=5.0)
    pixel = torch.full((512,), 27)
    o, d = generate_rays(cam, pixel, SampleStream(0, torch.arange(512), pixel), antialias=False)
    t = (-5.0 - o[:, 2]) / d[:, 2]
    p = o + t[:, None] * d
    assert torch.allclose(p, p[:1].expand_as(p), atol=1e-5)  # all lens samples meet on the plane
    assert (o[:, :2].norm(dim=-1) <= 0.3 + 1e-6).all() and o[:, :2].std() > 0.05


class _Counter:
    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *a, **k):
        self.calls += 1
        return self.fn(*a, **k)


def _count_calls(monkeypatch):
    import torchpt.camera as camera
    import torchpt.geometry.kernels as kernels
    import torchpt.integrator as integrator
    import torchpt.materials.dielectric as dielectric

    from torchpt.geometry.spheres import SphereSet

    counters = {
        # The sphere tests' entry point: on the CPU they run in C, not through the kernels.
        "sphere": (SphereSet, "closest"), "triangle": (kernels, "ray_triangle"),
        "refraction": (dielectric, "fresnel_dielectric"), "lens": (camera, "concentric_disk"),
        "sort": (integrator.torch, "sort"),
    }
    out = {}
    for key, (mod, name) in counters.items():
        c = _Counter(getattr(mod, name))
        if isinstance(mod, type):  # a method: the wrapper must bind like one
            def method(self, *a, _c=c, **k):
                return _c(self, *a, **k)
            monkeypatch.setattr(mod, name, method)
        else:
            monkeypatch.setattr(mod, name, c)
        out[key] = c
    return out


def test_absent_features_cost_nothing(monkeypatch):
    calls = _count_calls(monkeypatch)
    # accel='brute': the counters watch the torch kernels, which Embree ('auto' on CPU) bypasses.
    torchpt.render(cornell(8, 8, sphere=None, depth=3), spp=2,
                   settings=RenderSettings(accel="brute"))  # triangles, diffuse + emitter only
    assert calls["sphere"].calls == 0 and calls["refraction"].calls == 0
    assert calls["lens"].calls == 0 and calls["sort"].calls == 0  # one scattering type: no sort
    assert calls["triangle"].calls > 0


def test_present_features_are_used(monkeypatch):
    calls = _count_calls(monkeypatch)
    scene = cornell(8, 8, glass=True, depth=3)
    scene.camera.aperture = 0.1
    torchpt.render(scene, spp=2, settings=RenderSettings(accel="brute"))  # brute: see above
    assert all(c.calls > 0 for c in calls.values()), {k: c.calls for k, c in calls.items()}


def test_spheres_only_scene_has_no_triangle_test(monkeypatch):
    calls = _count_calls(monkeypatch)
    b = SceneBuilder()
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (50, 50, 50)), b.add_material("emitter", emission=1))
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (1, 1, 1)), b.add_material("diffuse"))
    b.camera = Camera(eye=(0, 0, 3), lookat=(0, 0, 0), width=4, height=4)
    torchpt.render(b.build(), spp=1, settings=RenderSettings(antialias=False))
    assert calls["triangle"].calls == 0 and calls["sphere"].calls > 0
