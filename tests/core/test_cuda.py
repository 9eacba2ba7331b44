"""CPU and CUDA agree (run on a GPU machine with ``pytest -m cuda``)."""

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]


@pytest.mark.parametrize("name", ["cornell", "cornell-spheres"])
@pytest.mark.parametrize("integrator", ["nee", "naive"])
def test_cuda_matches_cpu(name, integrator):
    scene = torchpt.load_scene(name)
    scene.camera.width = scene.camera.height = 32
    settings = RenderSettings(integrator=integrator, max_depth=5)
    cpu = torchpt.render(scene, spp=16, seed=2, device="cpu", settings=settings)
    gpu = torchpt.render(scene, spp=16, seed=2, device="cuda", settings=settings)
    g = gpu.color.cpu()
    # The same random numbers on both devices: images agree except where float rounding
    # sends a path down another branch.
    close = torch.isclose(g, cpu.color, rtol=1e-3, atol=1e-3).all(-1)
    assert close.float().mean() > 0.97
    assert abs(float(g.mean() - cpu.color.mean())) < 0.01 * float(cpu.color.mean())
    for k in ("normal", "albedo", "depth"):
        assert torch.allclose(gpu.aovs[k].cpu(), cpu.aovs[k], atol=1e-3), k


@pytest.mark.parametrize("name", ["cornell", "cornell-spheres"])
@pytest.mark.parametrize("fixed", [False, True])
def test_fused_diffuse_bounce_is_the_references(name, fixed):
    # The fused diffuse bounce (on by default where it takes the scene) against the torch
    # reference on the same device and random numbers: the same image to rounding.
    from torchpt.integrator import PathTracer
    from torchpt.options import TracerOptions

    scene = torchpt.load_scene(name).to("cuda")
    scene.camera.width = scene.camera.height = 32
    on = RenderSettings(max_depth=5, tracer=TracerOptions(fixed_shapes=fixed))
    off = RenderSettings(max_depth=5, tracer=TracerOptions(fixed_shapes=fixed, fused=False))
    assert PathTracer(scene, on)._fused_diffuse is not None
    a = torchpt.render(scene, spp=16, seed=2, settings=on).color.cpu()
    b = torchpt.render(scene, spp=16, seed=2, settings=off).color.cpu()
    assert torch.isclose(a, b, rtol=1e-3, atol=1e-4).all(-1).float().mean() > 0.99
    assert abs(float(a.mean() - b.mean())) < 2e-3 * float(b.mean())


def test_gradients_on_cuda():
    scene = torchpt.load_scene("cornell").to("cuda")
    scene.camera.width = scene.camera.height = 16
    p = scene.materials.base_color.clone().requires_grad_(True)
    scene.materials.base_color = p
    torchpt.render(scene, spp=4).color.mean().backward()
    assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_random_numbers_on_cuda_are_the_cpus():
    # A CUDA tracer hashes and stratifies in Triton (torchpt/sampling_cuda.py): uint32
    # products must wrap and the Sobol tables' lookups must land as on the CPU, bit for
    # bit, whether the render is compiled or not.
    from torchpt import sampling_cuda
    from torchpt.integrator import PathTracer
    from torchpt.sampling import SampleStream

    gen = torch.Generator().manual_seed(4)
    sample, pixel = torch.randint(0, 4096, (20000,), generator=gen), torch.randint(0, 1 << 20, (20000,), generator=gen)
    strata = {0: ((0, 1), (2, 3)), 1: ((1, 2), (5, 6), (0, 4))}
    cpu = SampleStream(9, sample, pixel, strata=strata)
    gpu = SampleStream(9, sample.cuda(), pixel.cuda(), strata=strata, functions=sampling_cuda.FUNCTIONS)
    for bounce, dims in ((0, 4), (1, 7), (1, 4), (3, 7)):
        assert torch.equal(gpu.uniform(bounce, dims).cpu(), cpu.uniform(bounce, dims)), (bounce, dims)
    for compile in (False, True):
        tracer = PathTracer(torchpt.load_scene("cornell").to("cuda"), RenderSettings(compile=compile))
        assert tracer.sampling is sampling_cuda.FUNCTIONS


@pytest.mark.parametrize("dynamic", [True, None])
def test_compiled_sphere_tests_on_cuda_are_the_cpus(dynamic):
    # compile: true runs the sphere tests (nearest hit, shadow rays) through inductor's
    # GPU code, unrolled over the spheres; under either dynamic-shape mode they answer
    # as the eager CPU test does, and fall back to nothing.
    import warnings

    from torchpt.geometry.accel_testing import random_rays
    from torchpt.geometry.spheres import SphereSet

    scene = torchpt.load_scene("cornell-spheres")
    cpu = SphereSet.from_scene(scene)
    gpu = SphereSet.from_scene(scene.to("cuda"))
    gpu.compile(dynamic)
    lo, hi = scene.triangles.vertices.reshape(-1, 3).amin(0), scene.triangles.vertices.reshape(-1, 3).amax(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        for n, seed in ((50000, 1), (31000, 2)):  # a second size: the dynamic graph
            o, d = random_rays(lo, hi, n, seed=seed)
            t_max = torch.rand(n, generator=torch.Generator().manual_seed(seed)) * float((hi - lo).norm())
            t0, i0 = cpu.closest(o, d)
            t1, i1 = gpu.closest(o.cuda(), d.cuda())
            assert int((i0 >= 0).sum()) > 1000 and torch.equal(i1.cpu(), i0)
            torch.testing.assert_close(t1.cpu(), t0, rtol=1e-5, atol=1e-5)
            near = (t0 - t_max).abs() > 1e-4 * t_max
            b1 = gpu.occluded(o.cuda(), d.cuda(), t_max.cuda()).cpu()
            assert torch.equal(b1[near], (t0 < t_max)[near])


def test_fused_shadow_kernel_on_cuda_is_the_reference():
    # The Triton shadow kernel (triangles, spheres and the atomic adds in one launch)
    # against any-hit of the torch BVH on the CPU and an index_add, on cornell-spheres'
    # walls, boxes and two spheres; rows with t_max 0 trace nothing.
    from torchpt.geometry.accel_testing import random_rays
    from torchpt.geometry.bvh import BVHIntersector
    from torchpt.geometry.bvh_triton import TritonBVHIntersector
    from torchpt.geometry.queries import add_unoccluded, add_unoccluded_by_mask

    scene = torchpt.load_scene("cornell-spheres")
    lo, hi = scene.triangles.vertices.reshape(-1, 3).amin(0), scene.triangles.vertices.reshape(-1, 3).amax(0)
    n = 300000
    o, d = random_rays(lo, hi, n, seed=4)
    g = torch.Generator().manual_seed(5)
    t_max = torch.rand(n, generator=g) * float((hi - lo).norm())
    t_max = torch.where(torch.rand(n, generator=g) < 0.2, 0.0, t_max)
    path, contrib = torch.randint(0, 1000, (n,), generator=g), torch.rand(n, 3, generator=g)
    start = torch.rand(1000, 3, generator=g)
    cpu = BVHIntersector.from_scene(scene)
    # Rays that end within float error of a surface may go either way: they carry nothing.
    t_hit = cpu.closest_hit(o, d).t
    contrib = torch.where(((t_hit - t_max).abs() < 1e-4 * t_max)[:, None], 0.0, contrib)
    want = add_unoccluded_by_mask(cpu, o, d, t_max, path, contrib, start)
    gpu = TritonBVHIntersector.from_scene(scene.to("cuda"))
    assert gpu.spheres is not None and gpu.kernel is not None
    got = add_unoccluded(gpu, o.cuda(), d.cuda(), t_max.cuda(), path.cuda(), contrib.cuda(), start.cuda().clone())
    blocked = cpu.any_hit(o, d, t_max)
    assert 0.1 < float(blocked.float().mean()) < 0.9
    torch.testing.assert_close(got.cpu(), want, rtol=1e-5, atol=1e-4)  # the order of the sums
