"""CUDA graphs of a batch's trace (torchpt.graphs): a replay is the eager trace, bit for
bit, and a render with graphs is the render without. The CUDA tests run on a GPU machine
with ``pytest -m cuda``; the decision where capture is possible is tested everywhere."""

import warnings

import pytest
import torch

import torchpt
from tests.core.test_fixed_shapes import _every_kind
from tests.scenes_for_tests import cornell
from torchpt.config import RenderSettings
from torchpt.graphs import GraphedTrace, capture_blockers, fixed_shapes_pay, graphed_trace
from torchpt.integrator import PathTracer
from torchpt.options import TracerOptions

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _rows(hw: int, s0: int, n: int, device):
    return torch.arange(hw, device=device).repeat(n), s0 + torch.arange(n, device=device).repeat_interleave(hw)


def test_fixed_shapes_default_to_where_batches_replay_as_graphs():
    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    auto = TracerOptions()
    plan = dict(tiled=False, replayed=False, repeats=3, autograd=False, profile_stages=False)
    assert fixed_shapes_pay(cuda, auto, **plan)
    assert not fixed_shapes_pay(cpu, auto, **plan)
    for change in (dict(repeats=2), dict(tiled=True), dict(replayed=True), dict(autograd=True),
                   dict(profile_stages=True)):
        assert not fixed_shapes_pay(cuda, auto, **{**plan, **change}), change
    assert not fixed_shapes_pay(cuda, TracerOptions(cuda_graphs=False), **plan)
    # an explicit setting is kept either way
    assert fixed_shapes_pay(cpu, TracerOptions(fixed_shapes=True), **plan)
    assert not fixed_shapes_pay(cuda, TracerOptions(fixed_shapes=False), **plan)


def test_a_render_reports_the_loop_it_ran():
    res = torchpt.render(cornell(8, 8), spp=2, device="cpu")
    assert res.settings["fixed_shapes"] is False
    forced = torchpt.render(cornell(8, 8), spp=2, device="cpu",
                            settings=RenderSettings(tracer=TracerOptions(fixed_shapes=True)))
    assert forced.settings["fixed_shapes"] is True
    assert torch.allclose(res.color, forced.color, rtol=1e-5, atol=1e-6)


def test_blockers_name_why_a_render_is_not_captured():
    scene = cornell(8, 8)
    cpu = PathTracer(scene, RenderSettings())
    reasons = capture_blockers(cpu, tiled=True, replayed=True, repeats=2)
    assert any("not CUDA" in r for r in reasons) and any("fixed_shapes" in r for r in reasons)
    assert any("tiled" in r for r in reasons) and any("replayed" in r for r in reasons)
    assert any("fewer than the 3" in r for r in reasons)
    assert not any("fewer" in r for r in capture_blockers(cpu, repeats=3))
    assert graphed_trace(cpu) is None
    with pytest.warns(UserWarning, match="cannot be captured"):
        assert graphed_trace(PathTracer(scene, RenderSettings(tracer=TracerOptions(cuda_graphs=True)))) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert graphed_trace(PathTracer(scene, RenderSettings(tracer=TracerOptions(cuda_graphs=False)))) is None
    fixed = PathTracer(scene, RenderSettings(tracer=TracerOptions(fixed_shapes=True)))
    assert not any("fixed_shapes" in r for r in capture_blockers(fixed))
    p = scene.materials.base_color.clone().requires_grad_(True)
    scene.materials.base_color = p
    assert any("autograd" in r for r in capture_blockers(PathTracer(scene, RenderSettings())))


# Compiled, each case is a cold inductor compile of tens of seconds on a GPU host: one of
# them runs with `-m cuda`, the others with `-m "cuda and slow"`.
_COMPILED_CASES = [("cornell", "nee", True)] + [
    pytest.param(n, i, True, marks=pytest.mark.slow) for n, i in
    (("cornell", "naive"), ("every-kind", "nee"), ("every-kind", "naive"))]


@pytest.mark.cuda
@needs_cuda
@pytest.mark.parametrize("name, integrator, compile", [
    (n, i, False) for n in ("cornell", "every-kind") for i in ("nee", "naive")] + _COMPILED_CASES)
def test_replay_is_the_eager_trace(name, integrator, compile):
    """Four batches of different samples: the first warms up, the second is captured,
    all later ones replay; each equals an eager trace of the same rows."""
    scene = (torchpt.load_scene("cornell") if name == "cornell" else _every_kind()).to("cuda")
    scene.camera.width = scene.camera.height = 64
    settings = RenderSettings(integrator=integrator, compile=compile, russian_roulette=True, rr_depth=2,
                              accel="triton", seed=3)
    tracer = PathTracer(scene, settings)
    assert tracer.fixed_shapes and not capture_blockers(tracer)
    graphs = GraphedTrace(tracer)
    hw = 64 * 64
    for i, s0 in enumerate((0, 4, 8, 12)):
        pixel, sample = _rows(hw, s0, 4, "cuda")
        got = graphs.trace(pixel, sample)
        want = tracer.trace(pixel, sample)
        assert graphs.captures == (0 if i < 1 else 1) and graphs.replays == max(0, i)
        # Radiance bit for bit (one atomic add per path and kernel); the AOV sums add
        # several samples per pixel with atomics, in any order.
        assert torch.equal(got.radiance, want.radiance), (s0, (got.radiance - want.radiance).abs().max())
        for k in want.aov_sums:
            assert torch.allclose(got.aov_sums[k], want.aov_sums[k], rtol=1e-5, atol=1e-6), k
    assert got.radiance.abs().sum() > 0


@pytest.mark.cuda
@needs_cuda
@pytest.mark.parametrize("integrator", ["nee", "naive"])
def test_render_with_graphs_is_the_render_without(integrator):
    scene = torchpt.load_scene("cornell")
    scene.camera.width = scene.camera.height = 64
    # Batches of 3, 3, 3, 3 and 1 spp: the first holds sample 0 (a size of its own), the
    # second warms up, the third is captured; the last, padded to 3, replays too.
    kw = dict(integrator=integrator, batch_spp=3, seed=1)
    on = torchpt.render(scene, spp=13, device="cuda",
                        settings=RenderSettings(**kw, tracer=TracerOptions(cuda_graphs=True)))
    off = torchpt.render(scene, spp=13, device="cuda",
                         settings=RenderSettings(**kw, tracer=TracerOptions(cuda_graphs=False)))
    assert on.settings["cuda_graphs"] == {"captures": 1, "replays": 3}
    assert off.settings["cuda_graphs"] == {"captures": 0, "replays": 0}
    assert on.spp == off.spp == 13
    # The film sums samples with atomics: equal up to the order of the additions.
    assert torch.allclose(on.color, off.color, rtol=1e-5, atol=1e-6)
    assert torch.allclose(on.variance, off.variance, rtol=1e-4, atol=1e-7)
    for k in off.aovs:
        assert torch.allclose(on.aovs[k], off.aovs[k], rtol=1e-5, atol=1e-6), k


@pytest.mark.cuda
@needs_cuda
@pytest.mark.parametrize("spp", [64, 1024, 1100])
def test_a_render_captures_at_most_twice(spp):
    """The default plan at 256²: a first batch of 16 spp, then up to 256 at a time (256
    from the first once the process has run these kernels: the earlier parameters); 1100
    spp ends with the rest padded to 256. A size met once is never captured, and the
    batch that holds sample 0 is a key of its own."""
    scene = torchpt.load_scene("cornell")
    scene.camera.width = scene.camera.height = 256
    res = torchpt.render(scene, spp=spp, device="cuda")
    g = res.settings["cuda_graphs"]
    assert g["captures"] <= 2 and res.spp == spp
    # fixed shapes only where the batches replay as graphs (eagerly compaction is faster)
    assert res.settings["fixed_shapes"] == (spp >= 1024)
    if spp >= 1024:
        assert g["captures"] == 1 and g["replays"] >= 2, g


class _EagerGraphs(GraphedTrace):
    """GraphedTrace's bookkeeping on the CPU: a 'capture' records nothing (or fails for the
    keys in ``fail``, as a spoiled CUDA capture raises), a 'replay' traces eagerly."""

    def __init__(self, tracer, fail=(), lock=None):
        super().__init__(tracer, capture_lock=lock)
        self.fail, self.locked_during_capture = set(fail), []

    def _warm_up(self, pixel, sample, holds_sample0, pixels, live):
        return self.tracer.trace(pixel, sample, holds_sample0, pixels, live)

    def _capture(self, pixel, sample, holds_sample0, pixels, live):
        if self.capture_lock is not None:
            self.locked_during_capture.append(self.capture_lock.locked())
        if (pixel.shape[0], bool(holds_sample0)) in self.fail:
            raise RuntimeError("CUDA error: operation failed due to a previous error during capture")
        self.captures += 1
        return (pixel.shape[0], bool(holds_sample0))

    def _replay(self, g, pixel, sample, live, pixels):
        self.replays += 1
        return self.tracer.trace(pixel, sample, g[1], pixels, live)


def test_a_failed_capture_leaves_the_other_batch_sizes_replaying():
    import threading

    scene = cornell(16, 12)
    tracer = PathTracer(scene, RenderSettings().validate())
    lock = threading.Lock()
    g = _EagerGraphs(tracer, fail={(192, True)}, lock=lock)
    hw = 192

    def batch(n, s0):
        pixel, sample = _rows(hw, s0, n, "cpu")
        return g.trace(pixel, sample, holds_sample0=s0 == 0)

    with pytest.warns(UserWarning, match="capture failed"):
        for _ in range(3):
            batch(1, 0)  # a film's first batch: seen, then its capture fails, then eager
    assert g.failed.startswith("CUDA error") and g.uncapturable == {(192, True, (0, hw))}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once
        for s0 in range(1, 5):
            batch(1, s0)  # another key: warm-up, capture, replays
        batch(1, 0)
    assert g.captures == 1 and g.replays == 3
    assert g.locked_during_capture == [True, True]  # the capture ran under the caller's lock
    assert not lock.locked()
