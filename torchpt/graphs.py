"""CUDA graphs of a batch's trace: captured once per batch size, replayed for every batch.

With fixed shapes (:attr:`TracerOptions.fixed_shapes <torchpt.options.TracerOptions>`)
:meth:`PathTracer.trace <torchpt.integrator.PathTracer.trace>` neither waits on the
device nor copies from the host between ray generation and the film, so the ~1000
kernels of one batch can be recorded as one CUDA graph and issued with one launch. A
batch is then bound by its kernels alone rather than by the host issuing them.

:class:`GraphedTrace` keeps one graph per (rows, holds sample 0, pixel range, camera).
The first batch of a size runs eagerly on a side stream (the warm-up the CUDA graph
API asks for: kernels compile, caches fill: first hits, camera constants, sampler
tables) and is that batch's result; the second of that size is captured and replayed,
and so is every later one. A render's batches come in at most two sizes (the first,
and the rest, the last padded with rows that carry no weight), so a render captures at
most once or twice, and a size that occurs once is never captured; a render with fewer
than :data:`MIN_REPEATS` batches of one size captures nothing.

What the graph reads besides its static inputs (the scene's tensors, the tracer's
caches) is read from the same memory at every replay: an in-place edit of a material
is seen, and so is a moved camera (:meth:`PathTracer.set_camera
<torchpt.integrator.PathTracer.set_camera>`); a camera of another size, field of view
or lens drops the graphs and captures again. Where capture is
impossible, :func:`capture_blockers` says why, and the render calls ``trace`` itself.
"""

from __future__ import annotations

import contextlib
import threading
import warnings
from dataclasses import dataclass

import torch

from torchpt.gradients import differentiable_tensors
from torchpt.integrator import BatchResult, PathTracer


#: Batches of one size a render needs before capturing pays: the first warms up, the
#: second is captured (a host pass like an eager batch's) and replayed, the rest replay.
MIN_REPEATS = 3


def capture_blockers(tracer: PathTracer, *, tiled: bool = False, replayed: bool = False,
                     repeats: int | None = None) -> list[str]:
    """Why ``tracer``'s batches cannot be CUDA graphs (empty: they can). The one place
    this is decided:

    - not on CUDA: graphs are a CUDA feature;
    - no fixed shapes: compaction and the material sort read sizes back (host syncs);
    - an accelerator whose queries sync (the torch BVH's traversal loop, the brute
      force's per-object culling, instancing): only ``capturable`` ones qualify;
    - ``profile_stages``: the stage timer synchronises around every stage;
    - autograd recording a scene tensor that requires grad: a replayed graph keeps no
      autograd graph, so the image would have no gradient;
    - a replayed render (``gradients: replay``): its backward traces each batch again,
      unpadded and eagerly, and must meet the forward's paths bit for bit;
    - tiled batches (an image larger than one batch): every tile would be a graph of
      its own, each holding a batch's working set;
    - fewer than :data:`MIN_REPEATS` batches of the render's most common size
      (``repeats``; None: not known): the capture would not pay for itself.

    Small batches are no reason: they are where issuing kernels costs the most.
    """
    out = plan_blockers(tracer.scene.device, tiled=tiled, replayed=replayed, repeats=repeats)
    if not tracer.fixed_shapes:
        out.append("tracer.fixed_shapes is off (compaction and sorting sync with the host)")
    if not getattr(tracer.accel, "capturable", False):
        out.append(f"the {type(tracer.accel).__name__} queries sync with the host")
    if tracer.timer.enabled:
        out.append("profile_stages synchronises around every stage")
    if torch.is_grad_enabled() and differentiable_tensors(tracer.scene):
        out.append("autograd records the render (scene tensors require grad)")
    return out


def plan_blockers(device: torch.device, *, tiled: bool = False, replayed: bool = False,
                  repeats: int | None = None) -> list[str]:
    """The reasons of :func:`capture_blockers` that the render's device and batch plan
    decide, before a tracer exists."""
    out = []
    if device.type != "cuda":
        out.append(f"the render is on {device.type}, not CUDA")
    if replayed:
        out.append("a replayed render traces its batches again eagerly")
    if tiled:
        out.append("the render is tiled (one graph per tile)")
    if repeats is not None and repeats < MIN_REPEATS:
        out.append(f"{repeats} batch(es) of one size, fewer than the {MIN_REPEATS} a capture pays for")
    return out


def fixed_shapes_pay(device: torch.device, options, *, tiled: bool, replayed: bool, repeats: int,
                     autograd: bool, profile_stages: bool) -> bool:
    """The default of ``tracer.fixed_shapes`` (``options``, a TracerOptions) for a
    render: on where its batches will replay as CUDA graphs, off elsewhere. Traced
    eagerly, the masked fixed-shape loop is slower than compaction (one 4M-path cornell
    batch on an H200: 198 against 169 ms; as a graph 154 ms): it only pays for the
    graphs it makes possible."""
    if options.fixed_shapes is not None:
        return options.fixed_shapes
    return (options.cuda_graphs is not False and not autograd and not profile_stages
            and not plan_blockers(device, tiled=tiled, replayed=replayed, repeats=repeats))


@dataclass
class _Captured:
    graph: torch.cuda.CUDAGraph
    pixel: torch.Tensor   # (P,) static inputs, copied into before each replay
    sample: torch.Tensor
    live: torch.Tensor
    out: BatchResult      # static outputs, overwritten by each replay


class GraphedTrace:
    """``tracer.trace`` through CUDA graphs (see the module doc); the same arguments and
    results, bit for bit. ``captures`` and ``replays`` count what it did. Should a
    capture fail all the same, it warns once (``failed`` keeps the first reason) and
    traces the batches of that key eagerly from then on; other keys keep their graphs.

    ``capture_lock``: held while capturing, so that another thread using the same GPU
    (the viewer's presenter) can hold it around its own work: some of a thread's CUDA
    calls (work on the legacy default stream, a device-wide synchronisation) spoil a
    capture in progress on another thread whatever the capture mode."""

    def __init__(self, tracer: PathTracer, capture_lock: threading.Lock | None = None) -> None:
        self.tracer = tracer
        self.capture_lock = capture_lock
        self.seen: set[tuple] = set()
        self.graphs: dict[tuple, _Captured] = {}
        self.captures = 0
        self.replays = 0
        self._pool = None  # one memory pool for all graphs: they never run at once
        self.failed: str | None = None  # why the first failed capture failed
        self.uncapturable: set[tuple] = set()  # keys whose capture failed: traced eagerly
        self._state = None

    def trace(self, pixel: torch.Tensor, sample: torch.Tensor, holds_sample0: bool = False,
              pixels: tuple[int, int] | None = None, live: torch.Tensor | None = None) -> BatchResult:
        cam = self.tracer.scene.camera
        pixels = pixels if pixels is not None else (0, cam.width * cam.height)
        # The graphs read the tracer's cached tensors in place: a moved camera is written
        # into its constants here, before any replay; a camera of another layout, first
        # hits of another placement, or caches rebuilt by a call outside this object
        # drop the graphs.
        self.tracer.camera_constants(pixel.device, self.tracer.scene.materials.base_color.dtype)
        state = self.tracer.graph_key()
        if state != self._state:
            self.graphs.clear()
            self.seen.clear()
        key = (pixel.shape[0], bool(holds_sample0), pixels)
        if key in self.graphs:
            return self._replay(self.graphs[key], pixel, sample, live, pixels)
        if key in self.uncapturable:
            return self.tracer.trace(pixel, sample, holds_sample0, pixels, live)
        if key not in self.seen:
            self.seen.add(key)
            result = self._warm_up(pixel, sample, holds_sample0, pixels, live)
        else:
            try:
                with self.capture_lock or contextlib.nullcontext():
                    self.graphs[key] = self._capture(pixel, sample, holds_sample0, pixels, live)
            except RuntimeError as e:  # an operator capture_blockers did not foresee, another thread
                why = str(e).splitlines()[0] if str(e) else type(e).__name__
                if self.failed is None:
                    warnings.warn(f"CUDA graph capture failed ({why}); batches of {key[0]} rows are traced "
                                  "without graphs", stacklevel=2)
                    self.failed = why
                self.uncapturable.add(key)
                return self.tracer.trace(pixel, sample, holds_sample0, pixels, live)
            result = self._replay(self.graphs[key], pixel, sample, live, pixels)
        self._state = self.tracer.graph_key()
        return result

    def _warm_up(self, pixel, sample, holds_sample0, pixels, live) -> BatchResult:
        """An eager trace on a side stream: compiles, first allocations and caches happen
        outside any capture, as torch.cuda.graph requires."""
        main = torch.cuda.current_stream(pixel.device)
        side = torch.cuda.Stream(pixel.device)
        side.wait_stream(main)
        with torch.cuda.stream(side):
            result = self.tracer.trace(pixel, sample, holds_sample0, pixels, live)
        main.wait_stream(side)
        for t in (result.radiance, result.material, *result.aov_sums.values()):
            if t is not None:
                t.record_stream(main)  # made on the side stream, read on the main one
        return result

    def _capture(self, pixel, sample, holds_sample0, pixels, live) -> _Captured:
        static_live = torch.ones_like(pixel, dtype=torch.bool) if live is None else live.clone()
        static_pixel, static_sample = pixel.clone(), sample.clone()
        if self._pool is None:
            self._pool = torch.cuda.graph_pool_handle()
        graph = torch.cuda.CUDAGraph()
        # thread_local: another thread's potentially unsafe calls (allocations) are allowed
        # meanwhile; the caller's capture_lock keeps out what would still spoil it.
        with torch.cuda.graph(graph, pool=self._pool, capture_error_mode="thread_local"):
            out = self.tracer.trace(static_pixel, static_sample, holds_sample0, pixels, static_live)
        self.captures += 1
        return _Captured(graph, static_pixel, static_sample, static_live, out)

    def _replay(self, g: _Captured, pixel, sample, live, pixels) -> BatchResult:
        g.pixel.copy_(pixel)
        g.sample.copy_(sample)
        if live is None:
            g.live.fill_(True)
        else:
            g.live.copy_(live)
        g.graph.replay()
        self.replays += 1
        out = g.out
        return BatchResult(radiance=out.radiance.clone(), pixel=pixel,
                           aov_sums={k: v.clone() for k, v in out.aov_sums.items()},
                           material=None if out.material is None else out.material.clone(),
                           pixel_start=pixels[0], pixel_count=pixels[1] - pixels[0])


def graphed_trace(tracer: PathTracer, *, tiled: bool = False, replayed: bool = False,
                  repeats: int | None = None, capture_lock: threading.Lock | None = None) -> GraphedTrace | None:
    """A :class:`GraphedTrace` of ``tracer`` as ``tracer.settings.tracer.cuda_graphs``
    asks (None: where :func:`capture_blockers` finds nothing; True: the same, with a
    warning naming the blockers; False: never), or None for plain calls. ``capture_lock``
    as in :class:`GraphedTrace`."""
    wanted = tracer.settings.tracer.cuda_graphs
    if wanted is False:
        return None
    blockers = capture_blockers(tracer, tiled=tiled, replayed=replayed, repeats=repeats)
    if blockers:
        if wanted:
            warnings.warn("tracer.cuda_graphs is on, but this render cannot be captured: " + "; ".join(blockers),
                          stacklevel=2)
        return None
    return GraphedTrace(tracer, capture_lock)
