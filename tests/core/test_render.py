"""End-to-end properties of the integrator on small scenes built in code."""

import math

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings
from torchpt.errors import ConfigError
from scenes_for_tests import cornell, furnace


def _render(scene, spp, **kw):
    seed = kw.pop("seed", 0)
    return torchpt.render(scene, spp=spp, seed=seed, settings=RenderSettings(**kw))


class TestFurnace:
    """Closed forms: inside a uniform emitter of radiance L."""

    def _centre_and_rim(self, img):
        h, w = img.shape[:2]
        return img[h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1], img[0, 0]

    def test_diffuse_sphere_reflects_albedo_times_L(self):
        r = _render(furnace("diffuse", albedo=0.5, radiance=2.0, depth=2), 64, integrator="naive")
        centre, rim = self._centre_and_rim(r.color)
        # Convex: the sphere sees only the emitter, so L_o = a * L exactly, with no noise.
        assert torch.allclose(centre, torch.full_like(centre, 1.0), atol=1e-4)
        assert torch.allclose(rim, torch.full_like(rim, 2.0))

    def test_diffuse_sphere_with_light_sampling_is_unbiased(self):
        # With NEE the same closed form holds in expectation (area sampling from inside the light).
        r = _render(furnace("diffuse", albedo=0.5, radiance=2.0, depth=2), 256, integrator="nee")
        centre, rim = self._centre_and_rim(r.color)
        h, w = r.color.shape[:2]
        se = r.variance[h // 2 - 1:h // 2 + 1, w // 2 - 1:w // 2 + 1].mean().sqrt() / 2
        assert abs(float(centre.mean()) - 1.0) < 4 * float(se) + 1e-4
        assert torch.allclose(rim, torch.full_like(rim, 2.0))

    def test_depth_one_sees_only_lights(self):
        r = _render(furnace("diffuse", depth=1), 4)
        centre, rim = self._centre_and_rim(r.color)
        assert (centre == 0).all() and torch.allclose(rim, torch.full_like(rim, 2.0))

    def test_glass_sphere_is_invisible_for_unbounded_depth(self):
        # Every path leaves the glass again; the eta^2 factors in and out cancel.
        r = _render(furnace("dielectric", radiance=1.5, depth=64), 32)
        assert torch.allclose(r.color, torch.full_like(r.color, 1.5), atol=2e-3)
        assert r.nonfinite_paths == 0

    def test_mirror_sphere_tints(self):
        r = _render(furnace("mirror", albedo=0.25, radiance=2.0, depth=3), 4)
        centre, _ = self._centre_and_rim(r.color)
        assert torch.allclose(centre, torch.full_like(centre, 0.5), atol=1e-5)


def test_image_orientation_red_wall_left_light_top():
    r = _render(cornell(32, 32, depth=3), 16)
    img = r.color
    left, right = img[:, :4].mean((0, 1)), img[:, -4:].mean((0, 1))
    assert left[0] > 1.5 * left[1] and right[1] > 1.5 * right[0]  # red left, green right
    rows, cols = torch.nonzero(img.mean(-1) > 4.0, as_tuple=True)  # the light itself (radiance 5)
    assert rows.numel() > 0 and rows.float().mean() < 12 and abs(cols.float().mean() - 15.5) < 2


def test_same_seed_same_image_and_batching_does_not_matter():
    scene = cornell(16, 16, glass=True)
    a = _render(scene, 8, batch_spp=8)
    b = _render(scene, 8, batch_spp=3)
    c = _render(scene, 8, seed=1)
    assert torch.allclose(a.color, b.color, atol=1e-5)
    assert not torch.allclose(a.color, c.color)


def test_sorting_and_compaction_do_not_change_the_image():
    scene = cornell(16, 16, glass=True)
    ref = _render(scene, 4)
    for kw in ({"sort_materials": False}, {"compact": False}, {"sort_materials": False, "compact": False}):
        other = _render(scene, 4, **kw)
        assert torch.allclose(ref.color, other.color, atol=1e-5), kw


def test_masked_shadow_rays_give_the_compacted_image():
    # GPUs trace every row's shadow ray under a mask, CPUs the usable ones compacted.
    from torchpt.options import TracerOptions
    scene = cornell(16, 16, glass=True)
    ref = _render(scene, 4, tracer=TracerOptions(masked_shadows=False))
    masked = _render(scene, 4, tracer=TracerOptions(masked_shadows=True))
    assert torch.allclose(ref.color, masked.color, atol=1e-5) and ref.color.abs().sum() > 0


def test_no_nan_or_inf_anywhere():
    r = _render(cornell(24, 24, glass=True), 8)
    assert torch.isfinite(r.color).all() and r.nonfinite_paths == 0
    for name, aov in r.aovs.items():
        assert torch.isfinite(aov).all(), name


def test_russian_roulette_is_unbiased():
    scene = cornell(8, 8, depth=6)
    plain = _render(scene, 512)
    rr = _render(scene, 512, russian_roulette=True, rr_depth=2)
    diff = (plain.color - rr.color).mean()
    se = math.sqrt(float((plain.variance + rr.variance).mean()) / 64)
    assert abs(float(diff)) < 4 * se + 1e-4


def test_gbuffer_contents():
    r = _render(cornell(16, 16, depth=2), 2, antialias=False)
    n, albedo, depth, mat = r.aovs["normal"], r.aovs["albedo"], r.aovs["depth"], r.aovs["material"]
    inner = (slice(1, -1), slice(1, -1))  # the outermost ring looks past the open box: misses
    assert torch.allclose(n[inner].norm(dim=-1), torch.ones(14, 14), atol=1e-4)
    assert (n[0].norm(dim=-1) == 0).all() and (mat[0] == -1).all() and (depth[0] == 0).all()
    # Bottom centre sees the floor: normal +y; the left column sees the red wall: normal +x.
    assert n[-2, 8, 1] > 0.99 and n[8, 1, 0] > 0.99
    assert torch.allclose(albedo[8, 1], torch.tensor([0.85, 0.35, 0.35]), atol=1e-5)
    assert (depth[inner] > 5).all() and (depth[inner] < 16).all()
    assert mat[8, 1, 0] == 2  # red is material 2 (light, white, red, ...)


def test_differentiable_wrt_wall_albedo_matches_finite_difference():
    scene = cornell(8, 8, depth=4, sphere=None)
    red = 2
    base = scene.materials.base_color.clone()

    def mean_pixel(color_table):
        scene.materials.base_color = color_table
        return _render(scene, 32, seed=7).color.mean()

    param = base.clone().requires_grad_(True)
    mean_pixel(param).backward()
    grad = param.grad[red, 0].item()
    h = 0.02
    plus, minus = base.clone(), base.clone()
    plus[red, 0] += h
    minus[red, 0] -= h
    with torch.no_grad():
        fd = (mean_pixel(plus) - mean_pixel(minus)).item() / (2 * h)
    assert grad > 0
    assert abs(grad - fd) < 0.02 * abs(fd) + 1e-6


def test_float64_tracing_matches_float32():
    # The same paths in both precisions: only rounding-level differences (auto accelerator).
    scene = torchpt.load_scene("cornell-spheres")
    scene.camera.width = scene.camera.height = 16
    a = _render(scene, 16, dtype="float32", max_depth=6)
    b = _render(scene, 16, dtype="float64", max_depth=6)
    assert abs(float(a.color.mean()) - float(b.color.mean())) < 0.01 * float(a.color.mean())
    close = torch.isclose(a.color.double(), b.color, rtol=1e-3, atol=1e-3).all(-1)
    assert close.float().mean() > 0.9


def test_dtype_follows_the_scene_unless_set():
    """A float64 scene renders in float64 when the settings leave dtype unset, and
    ``Scene.to(device)`` keeps a scene's precision; an explicit dtype still wins."""
    scene = torchpt.load_scene("cornell")
    scene.camera.width = scene.camera.height = 8
    assert scene.materials.base_color.dtype == torch.float32
    s64 = scene.to("cpu", torch.float64)
    assert s64.to("cpu").materials.base_color.dtype == torch.float64
    assert s64.to("cpu").camera is not None
    r64 = _render(s64, 2, max_depth=3)
    assert r64.color.dtype == torch.float64 and r64.settings["dtype"] == "float64"
    r32 = _render(scene, 2, max_depth=3)
    assert r32.color.dtype == torch.float32 and r32.settings["dtype"] == "float32"
    forced = _render(s64, 2, max_depth=3, dtype="float32")
    assert forced.color.dtype == torch.float32 and forced.settings["dtype"] == "float32"
    with pytest.raises(ConfigError, match="float16"):
        _render(scene, 2, dtype="float16")


def _grad_vs_fd(scene, column, mid, value, reduce, seeds=6, spp=16, fd_spp=128, h=0.05):
    """(mean, standard error) of autograd's d reduce(image) / d value over ``seeds``
    renders, and of a central finite difference at ``fd_spp`` (common seeds)."""
    import numpy as np

    base = getattr(scene.materials, column).detach().clone()

    def image(v, spp, seed, grad=False):
        p = torch.tensor(v, requires_grad=grad)
        rows = torch.tensor([mid])
        setattr(scene.materials, column, base.index_put((rows,), p.expand(base[mid].shape)[None]))
        return reduce(_render(scene, spp, seed=seed).color), p

    grads = []
    for s in range(seeds):
        out, p = image(value, spp, 100 + s, grad=True)
        out.backward()
        grads.append(p.grad.item())
    with torch.no_grad():
        fds = [(image(value + h, fd_spp, 500 + s)[0] - image(value - h, fd_spp, 500 + s)[0]).item() / (2 * h)
               for s in range(seeds)]
    setattr(scene.materials, column, base)
    g, f = np.array(grads), np.array(fds)
    return (g.mean(), g.std(ddof=1) / np.sqrt(seeds)), (f.mean(), f.std(ddof=1) / np.sqrt(seeds))


def test_roughness_gradient_matches_finite_difference():
    """Detached sampling: the sampled direction does not move with the roughness, so the
    derivative is ∂f/∂θ / pdf. Differentiating through the moving direction (what the
    tracer did before) was biased and ~8x noisier here: a metal sphere reflecting a
    checkered sky."""
    from scenes_for_tests import trs
    from torchpt.environment import Environment
    from torchpt.camera import Camera
    from torchpt.scene_builder import SceneBuilder

    b = SceneBuilder("glossy")
    ball = b.add_material("pbr", color=[0.9, 0.8, 0.6], metallic=1.0, roughness=0.4)
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (2, 2, 2)), ball)
    yy, xx = torch.meshgrid(torch.arange(16), torch.arange(32), indexing="ij")
    b.background = Environment.from_image(((yy + xx) % 2).float()[..., None].expand(16, 32, 3) * 2.0 + 0.05)
    b.camera = Camera(eye=(0, 0, 4), lookat=(0, 0, 0), up=(0, 1, 0), fov_y=35, width=12, height=12)
    b.max_depth = 2
    scene = b.build()
    for r in (0.3, 0.6):
        (g, g_se), (fd, fd_se) = _grad_vs_fd(scene, "roughness", ball, r, torch.mean)
        assert fd < 0 and abs(g - fd) < 3 * math.hypot(g_se, fd_se), (r, g, g_se, fd, fd_se)
        assert g_se < 0.2 * abs(fd), (r, g_se, fd)


def test_emission_gradient_with_two_lights_matches_finite_difference():
    """Lights are chosen by power, a sampling decision whose pdf is not differentiated;
    the derivative with respect to one light's emission matches a finite difference."""
    from scenes_for_tests import trs
    from torchpt.camera import Camera
    from torchpt.scene_builder import SceneBuilder

    b = SceneBuilder("two-lights")
    dim = b.add_material("emitter", emission=[1, 1, 1])
    bright = b.add_material("emitter", emission=[8, 8, 8])
    floor = b.add_material("diffuse", color=0.8)
    b.add_cube(trs((-2, 3, 0), (0, 0, 0), (1, 0.1, 1)), dim)
    b.add_cube(trs((2, 3, 0), (0, 0, 0), (1, 0.1, 1)), bright)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (10, 0.1, 10)), floor)
    b.camera = Camera(eye=(0, 1.5, 6), lookat=(0, 0, 0), up=(0, 1, 0), fov_y=40, width=12, height=12)
    b.max_depth = 2
    scene = b.build()
    (g, g_se), (fd, fd_se) = _grad_vs_fd(scene, "emission", dim, 1.0, torch.mean, h=0.2)
    assert fd > 0 and abs(g - fd) < 3 * math.hypot(g_se, fd_se) + 0.05 * fd, (g, g_se, fd, fd_se)
