"""``compile: true``: the torch.compile'd shading gives the eager image, and falls back."""

import warnings

import pytest
import torch

import torchpt
from torchpt.config import ConfigError, RenderSettings
from scenes_for_tests import cornell
from torchpt.geometry.transforms import trs
from torchpt.scene_builder import SceneBuilder

# torch's own compile machinery still calls a deprecated jit helper.
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")


def test_compiled_shading_matches_eager():
    from torch._dynamo.utils import counters

    # The independent sampler: the stratified pairs' graph alone compiles for about a
    # minute on a 2-core CPU with empty caches; its numbers are checked on their own below.
    scene = cornell(16, 16)
    eager = torchpt.render(scene, spp=4, settings=RenderSettings(integrator="nee", sampler="independent"))
    torch._dynamo.reset()
    counters.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # a fallback to eager would warn
        fused = torchpt.render(scene, spp=4, settings=RenderSettings(integrator="nee", sampler="independent",
                                                                     compile=True))
    assert counters["stats"]["unique_graphs"] >= 2  # the shading graphs were really compiled
    assert torch.isfinite(fused.color).all()
    # Fused arithmetic may round differently; the same paths are traced.
    assert torch.allclose(fused.color, eager.color, rtol=1e-4, atol=1e-5)
    assert eager.color.abs().sum() > 0


def test_compile_failure_falls_back_to_eager_with_a_warning(monkeypatch):
    def broken_compile(fn, **kwargs):
        def call(*args):
            raise RuntimeError("no compiler here")
        return call

    monkeypatch.setattr(torch, "compile", broken_compile)
    scene = cornell(8, 8)
    eager = torchpt.render(scene, spp=2, settings=RenderSettings(integrator="nee"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = torchpt.render(scene, spp=2, settings=RenderSettings(integrator="nee", compile=True))
    assert any("compile: true failed" in str(w.message) and "no compiler here" in str(w.message) for w in caught)
    assert torch.equal(r.color, eager.color)


def test_compile_setting_must_be_a_bool():
    with pytest.raises(ConfigError, match="compile must be true or false"):
        RenderSettings(compile="yes").validate()


def test_ray_queries_compile_only_where_measured_faster():
    from torchpt.compiling import compiles_ray_query
    from torchpt.geometry.intersect import make_intersector

    for query in ("spheres", "dense", "slab", "surfaces"):
        assert compiles_ray_query(query, "cuda")
    assert [compiles_ray_query(q, "cpu") for q in ("spheres", "dense", "slab", "surfaces")] == [True, True, False, False]
    with pytest.raises(ValueError, match="unknown ray query 'bvh'"):
        compiles_ray_query("bvh", "cpu")

    scene = torchpt.load_scene("cornell-spheres")  # 84 triangles and 2 spheres, on the CPU
    for accel in ("brute", "torch"):
        acc = make_intersector(scene, accel, compiled=True)
        assert acc.spheres.compiled  # the one-kernel unrolled test, on a CPU too
        assert not make_intersector(scene, accel, compiled=False).spheres.compiled
        if accel == "torch":
            assert acc.tris.compiled is False
    from torchpt.integrator import PathTracer
    tracer = PathTracer(scene, RenderSettings(compile=True))
    assert not tracer.surfaces.compiled  # not compiled on a CPU
    b = SceneBuilder("few")  # 24 triangles: brute force, tested densely when compiled
    m = b.add_material("diffuse", color=0.5)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (1, 1, 1)), m)
    b.add_cube(trs((0, 3, 0), (0, 0, 0), (1, 1, 1)), m)
    assert make_intersector(b.build(), "auto", compiled=True).dense
    assert not make_intersector(b.build(), "auto", compiled=False).dense


def test_compiled_sphere_test_gives_the_same_hits():
    # On GPUs compile: true runs the sphere tests compiled: elementwise, one sphere after
    # another up to UNROLL_SPHERES (a nearest-of-S reduction over a symbolic S is a slow
    # kernel), else with the object-space transform spelled out per component (fused)
    # instead of an einsum (a cuBLAS call per query). Hits, t and shadow answers agree.
    from torchpt.geometry.accel_testing import random_rays
    from torchpt.geometry.spheres import UNROLL_SPHERES, SphereSet, spheres_closest, spheres_occluded, to_objects

    b = SceneBuilder("balls")
    m = b.add_material("diffuse", color=0.5)
    for k in range(2):  # few: compiling the unrolled tests on a CPU takes seconds a sphere
        b.add_sphere(trs((k - 0.5, 0.3 * k, 0.0), (10.0 * k, 20.0, 0.0), (0.8, 0.5 + 0.1 * k, 0.6)), m)
    b.add_sphere(trs((0.0, 0.2, 0.0), (0.0, 0.0, 0.0), (0.9, 0.9, 0.9)), m)  # overlaps both
    scene = b.build()
    eager, fused = SphereSet.from_scene(scene), SphereSet.from_scene(scene)
    fused.compile()
    o, d = random_rays(torch.tensor([-4.0, -2, -2]), torch.tensor([4.0, 3, 2]), 16384, seed=2)
    t_max = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(1)) * 6
    A, bb = eager.A, eager.b
    torch.testing.assert_close(to_objects(A, o, True), to_objects(A, o, False), rtol=1e-6, atol=1e-6)
    t0, i0 = eager.closest(o, d)
    assert int((i0 >= 0).sum()) > 100
    blocked = eager.occluded(o, d, t_max)
    assert torch.equal(blocked, t0 < t_max) and 100 < int(blocked.sum()) < int((i0 >= 0).sum())
    for unroll in (UNROLL_SPHERES, 2):  # unrolled, and the spelled-out reduction
        t2, i2 = spheres_closest(A, bb, o, d, spelled=True, unroll=unroll)  # the function compile traces
        assert torch.equal(i2, i0)
        torch.testing.assert_close(t2, t0, rtol=1e-5, atol=1e-6)
        near = ((t0 - t_max).abs() > 1e-4 * t_max)  # a hit within rounding of t_max may go either way
        assert torch.equal(spheres_occluded(A, bb, o, d, t_max, spelled=True, unroll=unroll)[near], blocked[near])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        t1, i1 = fused.closest(o, d)
        blocked1 = fused.occluded(o, d, t_max)
    assert torch.equal(i0, i1)
    torch.testing.assert_close(t1, t0, rtol=1e-5, atol=1e-6)  # fused rounding; a grazing ray moves ~1e-7
    near = ((t0 - t_max).abs() > 1e-4 * t_max)
    assert torch.equal(blocked1[near], blocked[near])
    small = SphereSet(scene.spheres.to_object, pair_budget=3 * 1000)  # chunks of 1000 rays
    assert torch.equal(small.occluded(o, d, t_max), blocked) and torch.equal(small.closest(o, d)[1], i0)


@pytest.mark.slow  # a GPU path; 14 s of compile with empty caches on 2 cores
def test_compiled_surfaces_match_eager_ones():
    # On GPUs compile: true evaluates surfaces at hits compiled (triangle gathers and
    # interpolation, the sphere transforms spelled out per component). CPUs don't compile
    # it (compiles_ray_query), so the evaluator is asked to here: the same surfaces, no
    # fallback, and the mirrored sphere's tangent sign kept.
    from torch._dynamo.utils import counters
    from torchpt.geometry.accel_testing import random_rays
    from torchpt.geometry.intersect import make_intersector
    from torchpt.geometry.surface import SurfaceEvaluator

    b = SceneBuilder("mixed")
    m = b.add_material("diffuse", color=0.5)
    g = torch.Generator().manual_seed(4)
    v = torch.randn(40, 3, generator=g)
    faces = torch.stack([torch.randperm(40, generator=g)[:3] for _ in range(30)])
    b.add_mesh(v, faces, None, m,
               normals=torch.nn.functional.normalize(torch.randn(40, 3, generator=g), dim=1),
               uvs=torch.rand(40, 2, generator=g))
    b.add_sphere(trs((2.0, 0.5, 0.0), (30.0, 10.0, 0.0), (0.8, 1.2, 0.6)), m)
    b.add_sphere(trs((-2.0, 0.0, 1.0), (0.0, 0.0, 0.0), (-1.0, 1.0, 1.0)), m)  # mirroring
    scene = b.build()
    o, d = random_rays(torch.tensor([-4.0, -3, -3]), torch.tensor([4.0, 3, 3]), 8192, seed=5)
    hit = make_intersector(scene, "brute").closest_hit(o, d)
    keep = (hit.prim >= 0).nonzero().squeeze(1)
    o, d, hit = o[keep], d[keep], hit.select(keep)
    assert bool((hit.prim >= len(scene.triangles)).any()) and bool((hit.prim < len(scene.triangles)).any())
    torch._dynamo.reset()
    counters.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # a fallback to eager would warn
        fused = SurfaceEvaluator(scene, tangents=True, compiled=True)(o, d, hit)
    assert counters["stats"]["unique_graphs"] >= 2
    eager = SurfaceEvaluator(scene, tangents=True)(o, d, hit)
    for name in ("position", "geo_normal", "shading_normal", "uv", "tangent"):
        torch.testing.assert_close(getattr(fused, name), getattr(eager, name), rtol=1e-5, atol=1e-5, msg=name)
    assert torch.equal(fused.material, eager.material) and torch.equal(fused.front_face, eager.front_face)
    assert bool((eager.tangent[:, 3] < 0).any())  # the mirrored sphere
    # Against closed forms at the sphere hits: the point lies on the ray, and the normal is
    # along the gradient of |A x + b|², Aᵀ(A x + b), for to_object = [A | b].
    on = (hit.prim >= len(scene.triangles)).nonzero().squeeze(1)
    to_obj = scene.spheres.to_object[hit.prim[on] - len(scene.triangles)]
    A, bb = to_obj[:, :, :3], to_obj[:, :, 3]
    x = fused.position[on]
    torch.testing.assert_close(x, o[on] + hit.t[on, None] * d[on], rtol=0, atol=1e-4)
    grad = torch.nn.functional.normalize(torch.einsum("nji,nj->ni", A, torch.einsum("nij,nj->ni", A, x) + bb), dim=1)
    torch.testing.assert_close(fused.geo_normal[on], grad, rtol=0, atol=1e-4)
