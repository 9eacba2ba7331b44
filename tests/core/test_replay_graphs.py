"""A replayed render's backward as CUDA graphs (torchpt.graphs.GraphedBatchGradient):
the gradients equal the eager replay's and autograd's. CUDA only (``pytest -m cuda``)."""

import warnings

import pytest
import torch

import torchpt
from tests.core.test_gradients import _assert_same, _loss, _with_grads
from torchpt.config import RenderSettings
from torchpt.gradients import BatchGradient, batch_rays, holds_graph
from torchpt.graphs import GraphedBatchGradient, graphed_batch_gradient
from torchpt.integrator import PathTracer
from torchpt.options import TracerOptions

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]


def _cornell(size: int):
    scene = torchpt.load_scene("cornell").to("cuda")
    scene.camera.width = scene.camera.height = size
    return scene


def test_a_graphed_batch_gradient_is_the_eager_one():
    """Four batches of one size: the first warms up, the second is captured, every one
    after replays; each gives the eager step's gradient of the same rows."""
    scene, leaves = _with_grads(_cornell(32), {"materials.base_color"})
    with torch.enable_grad():
        tracer = PathTracer(scene, RenderSettings(seed=3, tracer=TracerOptions(fixed_shapes=True)))
    weight = torch.rand(32 * 32, 3, device="cuda")
    step = BatchGradient(tracer, list(leaves.values()), weight)
    assert not holds_graph(tracer)
    graphed = graphed_batch_gradient(step, repeats=4)
    assert isinstance(graphed, GraphedBatchGradient)
    for i, s0 in enumerate((4, 8, 12, 16)):
        pixel, sample = batch_rays(s0, 4, 0, 32 * 32, torch.device("cuda"))
        got = [g.clone() for g in graphed(pixel, sample, pixels=(0, 32 * 32))]
        want = step(pixel, sample, pixels=(0, 32 * 32))
        assert graphed.captures == (0 if i == 0 else 1) and graphed.replays == max(0, i)
        scale = float(want[0].abs().max())
        assert scale > 0
        # the backward's scatters add with atomics, in any order
        assert float((got[0] - want[0]).abs().max()) <= 1e-5 * scale, s0


@pytest.mark.parametrize("names", [{"materials.base_color"}, {"materials.emission"}])
def test_a_replayed_render_with_graphs_has_the_gradient_without(names, monkeypatch):
    """Eight batches of 2 spp: base colours replay as one graph; an emission feeds the
    light tables, so each batch gets a tracer of its own, eagerly. Both give autograd's
    gradient."""
    replays = []
    run = torch.cuda.CUDAGraph.replay
    monkeypatch.setattr(torch.cuda.CUDAGraph, "replay", lambda self: (replays.append(1), run(self))[1])
    out, images = {}, {}
    for mode, graphs in (("replay", True), ("replay", False), ("autograd", False)):
        scene, leaves = _with_grads(_cornell(32), names)
        s = RenderSettings(seed=5, gradients=mode, tracer=TracerOptions(replay_paths=2 * 32 * 32, cuda_graphs=graphs))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no failed capture
            r = torchpt.render(scene, spp=16, settings=s)
            before = len(replays)
            _loss(r.color).backward()
        backward_replays = len(replays) - before
        if (mode, graphs) == ("replay", True):
            # the forward's batches replay as graphs; the backward's only for base colours
            assert r.settings["cuda_graphs"]["replays"] >= 5
            assert (backward_replays >= 5) == (names == {"materials.base_color"}), backward_replays
        out[(mode, graphs)] = {k: v.grad for k, v in leaves.items()}
        images[(mode, graphs)] = r.color.detach()
    _assert_same(out[("replay", False)], out[("replay", True)], rtol=1e-4)
    _assert_same(out[("autograd", False)], out[("replay", True)], rtol=1e-4)
    assert torch.allclose(images[("replay", True)], images[("autograd", False)], rtol=1e-4, atol=1e-6)
