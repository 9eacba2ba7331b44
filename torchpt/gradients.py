"""Gradients of a render in memory bounded by one batch: path replay.

Plain autograd records every bounce of every sample, so its memory grows with the spp.
Here the forward pass renders with no graph, batch by batch, as a render without
gradients does. The backward pass receives dL/d(image) and traces each batch again with
the same random counters (seed, sample, pixel, bounce, dimension: :mod:`torchpt.sampling`),
this time under autograd, and backpropagates ⟨dL/dI, I_batch⟩ of that batch alone into
the scene's parameters before the next batch is traced. The graph of one batch is the
most that is ever held.

The replay reproduces the forward's paths exactly: it traces the same batches (the same
rows in the same order, so even kernels whose rounding depends on a row's position in a
tensor give the same bits), with the same accelerator, and every decision a path takes
(its BSDF lobe, Russian roulette, which rows are compacted away) depends only on its own
values and counters. Paths the film dropped as non-finite are dropped from the replay
too, and each pixel's radiance is divided by its own sample count, as the film does.

What is differentiated (both modes alike): everything a path computes from the scene's
tensors at fixed hit points; the ray queries are not (visibility, silhouettes: see
docs/inverse_rendering.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable

import torch

# Bytes of autograd graph per path in flight in a replayed batch, on top of the
# BYTES_PER_PATH working set of a batch without gradients, so that one batch's graph
# stays within the memory budget. Conservative: scripts/bench_gradients.py measured
# about 800 bytes a path with the Cornell box's base colours requiring grad (CPU);
# parameters that reach more of a path (vertices, textures, roughness) record more.
GRAPH_BYTES_PER_PATH = 3072


def batch_rays(s0: int, n: int, p0: int, p1: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(pixel, sample), both (n * (p1 - p0),) int64: samples s0 … s0 + n - 1 of pixels
    p0 … p1 - 1, sample-major. The render and its replay build a batch's rows here, so
    both trace the same rows in the same order."""
    pixel = torch.arange(p0, p1, device=device).repeat(n)
    sample = s0 + torch.arange(n, device=device).repeat_interleave(p1 - p0)
    return pixel, sample


# ---------------------------------------------------------------------------- scene tensors
def _children(obj: Any):
    """(key, value) of the tensors and sub-objects of a scene part; keys index lists by position."""
    if isinstance(obj, (list, tuple)):
        return list(enumerate(obj))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)]
    return []


def differentiable_tensors(scene: Any) -> dict[str, torch.Tensor]:
    """Every floating tensor of ``scene`` that requires grad, by dotted path
    (``materials.base_color``, ``textures.images.0``, ``background.image`` ...), each
    tensor once (a tensor stored twice keeps its first path)."""
    out: dict[str, torch.Tensor] = {}
    seen: set[int] = set()

    def walk(obj: Any, prefix: str) -> None:
        if isinstance(obj, torch.Tensor):
            if obj.requires_grad and id(obj) not in seen:
                seen.add(id(obj))
                out[prefix] = obj
            return
        for key, value in _children(obj):
            walk(value, f"{prefix}.{key}" if prefix else str(key))

    walk(scene, "")
    return out


def substitute(obj: Any, replacement: dict[int, torch.Tensor]) -> Any:
    """A copy of ``obj`` (a scene or any part of one) whose tensors ``t`` with
    ``id(t)`` in ``replacement`` are replaced; everything else is shared, not copied."""
    if isinstance(obj, torch.Tensor):
        return replacement.get(id(obj), obj)
    if isinstance(obj, (list, tuple)):
        items = [substitute(v, replacement) for v in obj]
        if all(a is b for a, b in zip(items, obj)):
            return obj
        return items if isinstance(obj, list) else type(obj)(items)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        changes = {}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            new = substitute(value, replacement)
            if new is not value:
                changes[f.name] = new
        return dataclasses.replace(obj, **changes) if changes else obj
    return obj


# ---------------------------------------------------------------------------- the replay
@dataclass
class RenderJob:
    """One render as the replay needs it.

    ``run()`` traces the batches into ``film`` (no graph) and appends each finished
    batch's (first sample, samples, first pixel, end pixel) to ``done``;
    ``make_tracer(scene, intersector)`` builds a tracer like the render's for ``scene``;
    ``reduce(tensors)`` sums gradients over processes (None: one process).
    """

    scene: Any
    tracer: Any
    film: Any
    run: Callable[[], None]
    make_tracer: Callable[[Any, Any], Any]
    done: list[tuple[int, int, int, int]] = field(default_factory=list)
    reduce: Callable[[list[torch.Tensor]], list[torch.Tensor]] | None = None

    def replay(self, grad_color: torch.Tensor, params: list[torch.Tensor]) -> list[torch.Tensor | None]:
        """d⟨grad_color, image⟩ / d(each of ``params``), traced again batch by batch."""
        film = self.film
        # The film's image is sum / count per pixel: each path's radiance enters its pixel
        # divided by that pixel's count.
        weight = grad_color.detach().reshape(-1, 3).to(film.sum.dtype) / film.counts.clamp_min(1)[:, None]
        leaves = [p.detach().requires_grad_(True) for p in params]
        totals: list[torch.Tensor | None] = [None] * len(leaves)
        with torch.enable_grad():
            scene = substitute(self.scene, {id(p): q for p, q in zip(params, leaves)})
            for s0, n, p0, p1 in self.done:
                # A tracer per batch: the tables it derives from the parameters (light
                # powers, the sky's) are then part of this batch's graph, which goes
                # whole with the batch's backward. Retaining a shared part instead is
                # refused by compiled backwards (compile: true), whose buffers are donated.
                tracer = self.make_tracer(scene, self.tracer.accel)
                pixel, sample = batch_rays(s0, n, p0, p1, weight.device)
                with torch.profiler.record_function("replay"):
                    batch = tracer.trace(pixel, sample, holds_sample0=(s0 == 0), pixels=(p0, p1))
                    L = batch.radiance
                    L = torch.where(torch.isfinite(L.detach()).all(-1, keepdim=True), L, 0.0)  # as the film drops them
                    inner = (L * weight.index_select(0, pixel)).sum()
                    if not inner.requires_grad:
                        continue  # nothing of this batch depends on the parameters
                    grads = torch.autograd.grad(inner, leaves, allow_unused=True)
                del tracer, batch, L, inner
                totals = [t if g is None else (g if t is None else t + g) for t, g in zip(totals, grads)]
        if self.reduce is not None:
            present = [i for i, t in enumerate(totals) if t is not None]
            summed = self.reduce([totals[i] for i in present]) if present else []
            for i, t in zip(present, summed):
                totals[i] = t
        return totals


class _Replay(torch.autograd.Function):
    """image = render(params) with no graph; backward: :meth:`RenderJob.replay`."""

    @staticmethod
    def forward(ctx, job: RenderJob, *params: torch.Tensor) -> torch.Tensor:
        job.run()
        # The scene holds the parameters; the replay maps them by identity into a copy
        # whose tensors are fresh leaves, so the originals themselves are kept (the job's).
        ctx.job = job
        ctx.params = params
        return job.film.color()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_color: torch.Tensor):
        grads = ctx.job.replay(grad_color, list(ctx.params))
        return (None, *grads)


def replayed_color(job: RenderJob, params: list[torch.Tensor]) -> torch.Tensor:
    """Run ``job`` and return its image (H, W, 3), differentiable in ``params`` (the
    scene's tensors that require grad) through the replay."""
    return _Replay.apply(job, *params)
