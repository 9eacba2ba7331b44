"""The fixed-shape bounce loop (the CUDA path: no compaction, no sort, no host sync) gives
the image of the compacting reference, forced onto the CPU here.

Both draw the same random numbers (hashed from seed, sample, pixel, bounce and
dimension), so every live path takes the same decisions; a dead row of the fixed path
only adds exact zeros. What may differ is float rounding."""

import pytest
import torch

import torchpt
from torch.utils._python_dispatch import TorchDispatchMode

from tests.scenes_for_tests import cornell
from torchpt.camera import Camera
from torchpt.config import RenderSettings
from torchpt.environment import Environment
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.transforms import trs
from torchpt.integrator import PathTracer
from torchpt.options import TracerOptions
from torchpt.scene_builder import SceneBuilder


def _every_kind(env: bool = True):
    """Every material kind, every texture slot, emitters (one textured), triangles and
    spheres, and an environment map."""
    g = torch.Generator().manual_seed(0)
    b = SceneBuilder("every-kind")
    lamp = b.add_material("emitter", emission=[6, 5, 4])
    glow = b.add_material("emitter", emission=3.0)
    b.set_texture(glow, "emission", torch.rand(4, 4, 3, generator=g))
    floor = b.add_material("pbr", color=0.8, metallic=0.3, roughness=0.5)
    b.set_texture(floor, "base_color", torch.rand(8, 8, 3, generator=g))
    b.set_texture(floor, "roughness_metallic", torch.rand(8, 8, 3, generator=g))
    b.set_texture(floor, "normal", (torch.rand(8, 8, 3, generator=g) * 0.4 + torch.tensor([0.3, 0.3, 0.6])))
    wall = b.add_material("diffuse", color=[0.7, 0.4, 0.3])
    kinds = [b.add_material("mirror", color=0.9), b.add_material("dielectric", ior=1.5),
             b.add_material("mixture", color=0.5, specular_color=0.8, p_reflect=0.3, p_refract=0.2, ior=1.4),
             b.add_material("rough_dielectric", ior=1.3, roughness=0.3),
             b.add_material("pbr", color=0.6, metallic=0.9, roughness=0.2)]
    b.add_cube(trs((0, -0.5, 0), (0, 0, 0), (8, 1, 8)), floor)
    b.add_cube(trs((0, 2, -3), (0, 0, 0), (8, 5, 0.2)), wall)
    b.add_cube(trs((0, 4, 0), (20, 10, 0), (1.5, 0.2, 1.5)), lamp)
    b.add_sphere(trs((2.5, 2.5, -1), (0, 0, 0), (0.8, 0.8, 0.8)), glow)
    for i, m in enumerate(kinds):
        b.add_sphere(trs((-2.4 + 1.2 * i, 0.5, 0.5 * (i % 2)), (0, 0, 0), (1, 1, 1)), m)
    b.camera = Camera(eye=(0, 2, 5), lookat=(0, 0.5, 0), width=16, height=12, fov_y=60)
    if env:
        sky = torch.rand(8, 16, 3, generator=g) * 2
        b.background = Environment.from_image(sky)
    b.max_depth = 6
    return b.build()


def _tracers(scene, **kw):
    fixed = RenderSettings(tracer=TracerOptions(fixed_shapes=True), **kw)
    ref = RenderSettings(tracer=TracerOptions(fixed_shapes=False), **kw)
    return PathTracer(scene, fixed), PathTracer(scene, ref)


def _batch(scene, spp: int, s0: int = 0):
    hw = scene.camera.width * scene.camera.height
    pixel = torch.arange(hw).repeat(spp)
    sample = s0 + torch.arange(spp).repeat_interleave(hw)
    return pixel, sample


def _assert_same(a, b):
    assert torch.allclose(a.radiance, b.radiance, rtol=1e-5, atol=1e-6), (a.radiance - b.radiance).abs().max()
    assert a.radiance.abs().sum() > 0
    for k in a.aov_sums:
        assert torch.allclose(a.aov_sums[k], b.aov_sums[k], rtol=1e-5, atol=1e-6), k
    assert (a.material is None) == (b.material is None)
    if a.material is not None:
        assert torch.equal(a.material, b.material)


@pytest.mark.parametrize("integrator", ["nee", "naive"])
@pytest.mark.parametrize("roulette", [False, True])
@pytest.mark.parametrize("env", [True, False])
def test_fixed_shapes_match_the_compacting_path(integrator, roulette, env):
    scene = _every_kind(env)
    fixed, ref = _tracers(scene, integrator=integrator, russian_roulette=roulette, rr_depth=2, seed=5)
    assert fixed.fixed_shapes and not ref.fixed_shapes and ref.plan.use_sort
    pixel, sample = _batch(scene, 3)
    _assert_same(fixed.trace(pixel, sample, holds_sample0=True), ref.trace(pixel, sample, holds_sample0=True))


@pytest.mark.parametrize("cache", [True, False])
@pytest.mark.parametrize("sort", [True, False])
def test_fixed_shapes_match_with_first_hit_cache_and_without_sort(cache, sort):
    scene = cornell(16, 16, sphere="mirror", glass=True)
    kw = dict(antialias=False, first_hit_cache=cache, sort_materials=sort, seed=2)
    fixed, ref = _tracers(scene, **kw)
    assert fixed.cache_first_hit == cache
    pixel, sample = _batch(scene, 4, s0=3)
    _assert_same(fixed.trace(pixel, sample), ref.trace(pixel, sample))


def test_fixed_shapes_give_the_same_gradients():
    """Every kind shades every row: the rows it drops must not leak NaN or any other
    gradient past the mask."""
    grads = []
    for fixed in (True, False):
        scene = _every_kind()
        p = scene.materials.base_color.detach().clone().requires_grad_(True)
        r = scene.materials.roughness.detach().clone().requires_grad_(True)
        scene.materials.base_color, scene.materials.roughness = p, r
        s = RenderSettings(seed=1, max_depth=4, gradients="autograd", tracer=TracerOptions(fixed_shapes=fixed))
        torchpt.render(scene, spp=1, settings=s).color.sum().backward()
        grads.append((p.grad, r.grad))
    for a, b in zip(*grads):
        assert torch.isfinite(a).all() and a.abs().sum() > 0
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)


def test_padding_rows_add_nothing():
    scene = cornell(8, 8)
    fixed, _ = _tracers(scene, seed=1)
    pixel, sample = _batch(scene, 2)
    plain = fixed.trace(pixel, sample, holds_sample0=True)
    pad = torch.arange(64)  # a third sample's rows, marked as padding
    live = torch.cat([torch.ones(128, dtype=torch.bool), torch.zeros(64, dtype=torch.bool)])
    padded = fixed.trace(torch.cat([pixel, pad]), torch.cat([sample, torch.full((64,), 2)]), holds_sample0=True,
                         live=live)
    assert torch.equal(padded.radiance[128:], torch.zeros(64, 3))
    assert torch.allclose(padded.radiance[:128], plain.radiance, rtol=1e-6, atol=1e-7)
    for k in plain.aov_sums:
        assert torch.allclose(padded.aov_sums[k], plain.aov_sums[k], rtol=1e-6, atol=1e-7), k
    assert torch.equal(padded.material, plain.material)


# Operators that make the host wait for the device (a data-dependent size or a value
# read back), or copy host memory in: none can be inside a captured CUDA graph.
SYNCING = {"aten.nonzero.default", "aten._local_scalar_dense.default", "aten.masked_select.default",
           "aten.lift_fresh.default", "aten.unique_dim.default", "aten._unique2.default", "aten.bincount.default",
           "aten.repeat_interleave.Tensor", "aten.argsort.default", "aten.sort.default", "aten.sort.stable"}


class _Syncs(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.seen: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func)
        bool_index = name.startswith("aten.index.Tensor") and any(
            i is not None and i.dtype == torch.bool for i in args[1])
        if name in SYNCING or bool_index:
            self.seen.append(name)
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("scene_fn", [lambda: _every_kind(True), lambda: cornell(16, 16, glass=True)])
@pytest.mark.parametrize("integrator", ["nee", "naive"])
def test_fixed_shapes_trace_has_no_host_sync(scene_fn, integrator):
    """After one warm batch (which builds the cached tables, as a graph's warm-up does),
    a batch runs no operator that waits on the device or copies from the host."""
    scene = scene_fn()
    settings = RenderSettings(integrator=integrator, russian_roulette=True, rr_depth=2,
                              tracer=TracerOptions(fixed_shapes=True))
    dense = BruteForce.from_scene(scene, dense=True)  # the query a compiled render of a small scene uses
    assert dense.capturable
    tracer = PathTracer(scene, settings, intersector=dense)
    pixel, sample = _batch(scene, 2)
    tracer.trace(pixel, sample, holds_sample0=True)
    with _Syncs() as probe:
        tracer.trace(pixel, sample + 2, holds_sample0=True)
    assert probe.seen == []
    # ... and the probe sees the reference path's syncs.
    _, ref = _tracers(scene, integrator=integrator)
    with _Syncs() as probe:
        ref.trace(pixel, sample, holds_sample0=True)
    assert "aten.nonzero.default" in probe.seen
