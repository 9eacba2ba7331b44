"""What a render pays once: the batch plan, the warm-up split of its time, and
first-hit caching (pixel-centre camera rays traced once per pixel)."""

import dataclasses
import os
import subprocess
import sys

import pytest
import torch

import torchpt
from torchpt.api import WarmupClock, plan_batches
from torchpt.config import RenderSettings
from torchpt.integrator import PathTracer
from scenes_for_tests import cornell

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _render(scene, spp, **kw):
    return torchpt.render(scene, spp=spp, seed=kw.pop("seed", 3), settings=RenderSettings(**kw))


class CountingIntersector:
    """The scene's intersector, counting the rays of its closest-hit queries."""

    def __init__(self, inner):
        self.inner, self.num_triangles, self.rays = inner, inner.num_triangles, 0

    def closest_hit(self, o, d):
        self.rays += o.shape[0]
        return self.inner.closest_hit(o, d)

    def any_hit(self, o, d, t_max):
        return self.inner.any_hit(o, d, t_max)


class TestBatchPlan:
    def test_cuda_batches_start_small_then_take_the_cap(self):
        # 512² at 64 spp: a first batch of 2^20 paths (4 spp), then the rest in one
        # batch (the cap is 64 spp of 512², 2^24 paths, within a 20 GB budget).
        plan = list(plan_batches(512, 512, 64, RenderSettings(memory_budget_mb=20000), "cuda"))
        assert [n for _, n, _, _ in plan] == [4, 60]
        plan = list(plan_batches(512, 512, 256, RenderSettings(memory_budget_mb=20000), "cuda"))
        assert [n for _, n, _, _ in plan] == [4, 64, 64, 64, 60]
        # The CPU still doubles: an interrupted render keeps something early.
        assert [n for _, n, _, _ in plan_batches(64, 64, 512, RenderSettings(), "cpu")] == [128, 256, 128]

    def test_warm_cuda_batches_all_take_the_cap(self):
        # Kernels already loaded: no warm-up to separate, and a small batch would be
        # bound by the host's launches. The CPU plan does not change.
        s = RenderSettings(memory_budget_mb=20000)
        assert [n for _, n, _, _ in plan_batches(512, 512, 64, s, "cuda", warm=True)] == [64]
        assert [n for _, n, _, _ in plan_batches(512, 512, 256, s, "cuda", warm=True)] == [64, 64, 64, 64]
        assert [n for _, n, _, _ in plan_batches(64, 64, 512, RenderSettings(), "cpu", warm=True)] == [128, 256, 128]

    def test_a_finished_render_warms_its_kernel_key_only(self):
        # In a fresh process: nothing is warm before its first render.
        code = """
import dataclasses, torch, torchpt
from torchpt.api import kernel_key, kernels_warm
from torchpt.config import RenderSettings
scene = torchpt.load_scene("cornell")
scene.camera.width = scene.camera.height = 8
st = RenderSettings(integrator="naive", max_depth=2)
key = kernel_key(scene, st, torch.device("cpu"))
other = kernel_key(scene, dataclasses.replace(st, integrator="nee"), torch.device("cpu"))
before = kernels_warm(key)
torchpt.render(scene, spp=1, seed=1, device="cpu", settings=st)
print(key != other, before, kernels_warm(key), kernels_warm(other))
"""
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                           env=dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")))
        assert r.returncode == 0, r.stderr[-2000:]
        assert r.stdout.split() == ["True", "False", "True", "False"]


class TestWarmup:
    def test_first_batch_overhead_is_its_excess_over_the_steady_rate(self, monkeypatch):
        clock = iter([0.0, 3.0, 4.0])  # construction, end of batch 1, unused
        monkeypatch.setattr(torchpt.api.time, "perf_counter", lambda: next(clock))
        w = WarmupClock(torch.device("cpu"))
        w.batch_done(100)  # 3 s for 100 paths
        w.batch_done(300)
        split = w.split(elapsed=6.0)  # the later 300 paths took 3 s: 0.01 s a path
        assert split["first_batch"] == 3.0
        assert split["warmup"] == pytest.approx(2.0) and split["steady"] == pytest.approx(4.0)

    def test_one_batch_has_no_warmup_to_separate(self, monkeypatch):
        clock = iter([0.0, 3.0])
        monkeypatch.setattr(torchpt.api.time, "perf_counter", lambda: next(clock))
        w = WarmupClock(torch.device("cpu"))
        w.batch_done(100)
        assert w.split(3.0) == {"first_batch": 3.0, "warmup": 0.0, "steady": 3.0}

    def test_render_reports_setup_warmup_and_steady(self):
        r = _render(cornell(8, 8, depth=3), 3, batch_spp=1)
        st = r.stage_seconds
        assert {"setup", "first_batch", "warmup", "steady"} <= set(st)
        assert st["warmup"] >= 0 and st["steady"] == pytest.approx(r.time_seconds - st["warmup"])
        assert st["first_batch"] <= r.time_seconds


class TestFirstHitCache:
    @pytest.mark.parametrize("glass", [False, True])
    def test_same_image_as_tracing_every_first_hit(self, glass):
        # Without jitter every sample of a pixel starts with the same ray: the cached first
        # hit is that ray's hit, so the image (not only its expectation) is the same.
        scene = cornell(12, 10, depth=4, glass=glass)
        on = _render(scene, 4, antialias=False, batch_spp=2)
        off = _render(scene, 4, antialias=False, batch_spp=2, first_hit_cache=False)
        torch.testing.assert_close(on.color, off.color, atol=1e-6, rtol=1e-5)
        for k in off.aovs:
            torch.testing.assert_close(on.aovs[k], off.aovs[k], atol=1e-6, rtol=1e-5, msg=k)

    def test_first_hits_traced_once_per_pixel(self):
        scene = cornell(16, 16)
        ref = CountingIntersector(PathTracer(scene, RenderSettings()).accel)
        for cache, first_rays in ((True, 16 * 16), (False, 3 * 16 * 16)):
            acc = CountingIntersector(ref.inner)
            settings = RenderSettings(antialias=False, first_hit_cache=cache, max_depth=1)
            tracer = PathTracer(scene, settings, intersector=acc)
            assert tracer.cache_first_hit == cache
            pixel = torch.arange(256).repeat(3)
            tracer.trace(pixel, torch.arange(3).repeat_interleave(256))
            assert acc.rays == first_rays  # depth 1: the first hits are all there is
            tracer.trace(pixel, 3 + torch.arange(3).repeat_interleave(256))
            assert acc.rays == first_rays * (1 if cache else 2)  # the next batch reuses them
            if cache:  # a camera moved in place is seen
                tracer.scene.camera.eye = (0.0, 5.0, 9.0)
                tracer.trace(pixel, torch.arange(3).repeat_interleave(256))
                assert acc.rays == 2 * first_rays
                tracer.scene.camera.pose = torch.eye(3, 4)  # a pose set, then edited in place
                tracer.trace(pixel, torch.arange(3).repeat_interleave(256))
                assert acc.rays == 3 * first_rays
                with torch.no_grad():
                    tracer.scene.camera.pose[0, 3] += 0.1
                tracer.trace(pixel, torch.arange(3).repeat_interleave(256))
                assert acc.rays == 4 * first_rays

    @pytest.mark.parametrize("what", ["antialias", "lens", "grad"])
    def test_not_used_where_first_rays_differ(self, what):
        scene = cornell(8, 8, depth=3)
        settings = RenderSettings(antialias=what == "antialias")
        if what == "lens":
            scene = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, aperture=0.2))
        if what == "grad":
            scene.triangles.vertices.requires_grad_(True)
        assert not PathTracer(scene, settings).cache_first_hit
        if what != "grad":  # and the setting changes nothing there
            a = torchpt.render(scene, spp=2, seed=1, settings=settings)
            b = torchpt.render(scene, spp=2, seed=1, settings=dataclasses.replace(settings, first_hit_cache=False))
            assert torch.equal(a.color, b.color)

    def test_tiled_render_equals_the_whole_image(self):
        # Tiles of one sample each: nothing to reuse, so they trace their first hits.
        from torchpt.options import TracerOptions
        scene = cornell(16, 12, depth=4)
        whole = _render(scene, 3, antialias=False, batch_spp=3)
        tiled = _render(scene, 3, antialias=False, memory_budget_mb=1,
                        tracer=TracerOptions(min_tile_pixels=1, bytes_per_path=2**20 // 100))  # 100-path tiles
        torch.testing.assert_close(tiled.color, whole.color, atol=1e-5, rtol=1e-5)


class TestSetup:
    def test_det3_is_the_determinant(self):
        from torchpt.geometry.transforms import det3

        g = torch.Generator().manual_seed(0)
        m = torch.randn(200, 3, 3, generator=g, dtype=torch.float64)
        m[0] = torch.tensor([[1.0, 2, 3], [2, 4, 6], [0, 1, 5]])  # singular
        m[1] = torch.diag(torch.tensor([2.0, -3.0, 0.5]))  # a mirror: negative
        want = torch.linalg.det(m)
        torch.testing.assert_close(det3(m), want, rtol=1e-12, atol=1e-12)
        assert det3(m[0]).abs() < 1e-12 and det3(m[1]) == -3.0

    def test_tracer_setup_runs_no_lu_determinant(self):
        # On CUDA an LU-based det (or the SVD) loads a solver library on first use: tenths
        # of a second of the first render for a sphere's 3x3 map. The setup takes the
        # determinants in closed form, and the sphere's singular values on the CPU.
        from torch.utils._python_dispatch import TorchDispatchMode

        class Ops(TorchDispatchMode):
            seen = set()

            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                self.seen.add(str(func).split(".")[1])
                return func(*args, **(kwargs or {}))

        scene = torchpt.load_scene("cornell")  # has a sphere
        assert scene.spheres is not None and len(scene.spheres) > 0
        with Ops() as ops:
            PathTracer(scene, RenderSettings(accel="torch"))
        assert "linalg_cross" in ops.seen  # (the mode sees the setup's ops)
        assert not {"_linalg_det", "linalg_lu_factor_ex", "linalg_inv_ex"} & ops.seen, ops.seen


class RecordingKernel:
    """Stands in for ``bvh_triton.trace_kernel``: records each launch's arguments as the
    compile sees them (dtypes of tensors, ints, constexprs and options)."""

    def __init__(self):
        self.launches, self.modes = [], []

    def __getitem__(self, grid):
        def launch(*args, **kwargs):
            self.launches.append((tuple(a.dtype if isinstance(a, torch.Tensor) else type(a) for a in args), kwargs))
            self.modes.append(args[-1])
            args[11].fill_(-1)  # out_j: no hits
        return launch


def test_every_query_launches_the_kernel_the_background_compile_builds(monkeypatch):
    # One compiled kernel serves closest hits, any hits and shadow rays, and the
    # arguments the tracer's construction compiles it with (trace_kernel_arguments) are
    # the launches' own: were a pointer's dtype or a constexpr to differ, a render
    # would compile a second kernel.
    pytest.importorskip("triton")
    from torchpt.geometry import bvh_triton
    from torchpt.geometry.bvh_build import build_bvh

    if not bvh_triton.available():
        pytest.skip("triton does not import")
    rec = RecordingKernel()
    monkeypatch.setattr(bvh_triton, "trace_kernel", rec)
    scene = cornell(4, 4)
    v = scene.triangles.vertices
    k = bvh_triton.TritonTriangles(v, build_bvh(v, max_leaf=bvh_triton.LEAF_SIZE), block=32, warps=1)
    o, d = torch.zeros(5, 3, dtype=torch.float64), torch.nn.functional.normalize(torch.ones(5, 3), dim=1)
    k.query(o.float(), d)
    k.query(o.float(), d, torch.ones(5), any_hit=True)
    k.occluded(o.float(), d, torch.ones(5))
    path = torch.arange(5, dtype=torch.int32)  # (cast to the int64 the compile assumes)
    k.add_unoccluded(o.float(), d, torch.ones(5), path, torch.ones(5, 3), torch.zeros(5, 3), torch.zeros(2, 12))
    args, kwargs = bvh_triton.trace_kernel_arguments(32, 1)
    want = tuple(type(a) if isinstance(a, int) else a for a in args)
    assert len(rec.launches) == 4
    for got, got_kw in rec.launches:
        assert got == want and got_kw == kwargs
    assert rec.modes == [bvh_triton.CLOSEST, bvh_triton.ANY, bvh_triton.ANY, bvh_triton.SHADOW]


@pytest.mark.slow
def test_trace_kernel_compiles_for_sm90_on_the_cpu():
    # Triton compiles for a CUDA target without a GPU (what `torchpt bench
    # triton-compile` times): the kernel keeps its registers (no local-memory spills).
    pytest.importorskip("triton")
    from torchpt.bench.triton_compile import compile_once, render_kernels

    (name, fn, args, kwargs), = render_kernels()
    try:
        out = compile_once(fn, args, kwargs, arch=90)
    except Exception as e:  # e.g. a Triton without the NVIDIA backend
        pytest.skip(f"no sm_90 compile here: {e}")
    assert out["seconds"] > 0 and out["ttgir_s"] > 0
    if "registers" in out:
        assert 0 < out["registers"] <= 255 and out["local_bytes"] == 0


def _compiled_variants(kernel) -> int:
    """Compiled specialisations of a Triton kernel in this process, on every device."""
    return sum(len(entry[0]) for entry in getattr(kernel, "device_caches", {}).values())


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_triton_kernel_compiles_once_whatever_the_ray_counts_and_trees():
    # Ray counts change every bounce and batch (compaction); were they specialised on
    # (N == 1, N % 16 == 0), a render would compile the kernel two or three times. Closest
    # hits and shadow rays are one kernel, the tree depth a runtime argument, and the
    # background compile of the tracer's construction is the kernel the launches run.
    pytest.importorskip("triton")
    from torchpt.geometry import bvh_triton

    before = _compiled_variants(bvh_triton.trace_kernel)  # (other tests' launch shapes may differ)
    for name, spp in (("cornell", 1), ("cornell", 3), ("cornell-spheres", 7)):  # two tree depths
        scene = torchpt.load_scene(name)
        scene.camera.width, scene.camera.height = 64, 48
        torchpt.render(scene, spp=spp, seed=spp, device="cuda", settings=RenderSettings(accel="triton"))
    after = _compiled_variants(bvh_triton.trace_kernel)
    assert after >= 1 and after - before <= 1, (before, after)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_first_hit_cache_on_cuda_gives_the_same_image():
    scene = torchpt.load_scene("cornell")  # the Triton BVH's hits, cached
    scene.camera.width, scene.camera.height = 64, 48
    on, off = (torchpt.render(scene, spp=8, seed=4, device="cuda",
                              settings=RenderSettings(antialias=False, batch_spp=2, first_hit_cache=c))
               for c in (True, False))
    torch.testing.assert_close(on.color, off.color, atol=1e-5, rtol=1e-4)


def test_compiled_shading_runs_one_row_calls_eagerly(monkeypatch):
    # A one-row call of a function compiled with dynamic shapes would compile it again.
    compiled = []
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: (lambda *a: compiled.append(a[0].shape[0]) or fn(*a)))
    tracer = PathTracer(cornell(8, 8, depth=2), RenderSettings(compile=True))
    z = torch.zeros(5, 3)
    for n in (1, 0, 2, 5):
        lit = torch.arange(n)
        w = tracer._mis_weight_of_hit(lit, z, z + torch.tensor([0.0, 0.0, 1.0]), torch.ones(5), torch.ones(5) > 0,
                                      torch.ones(5), torch.zeros(5, dtype=torch.int64), z, z)
        assert w.shape == (n,)
    assert compiled == [2, 5]  # the compiled function saw only the calls of two rows or more
