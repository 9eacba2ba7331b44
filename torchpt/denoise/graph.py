"""The fused CUDA path of :func:`~torchpt.denoise.atrous` captured as one CUDA graph.

A fused call is 1 + L kernel launches. Each launch costs tens of microseconds of host
time, and a 1080p level runs in about 0.1 ms, so the GPU idles between them; a replayed
graph has no such gaps (docs/denoiser.md has the H100 figures). It captures the raw
formula (``features="raw"``). The price is the
usual CUDA-graph contract: the graph reads and writes fixed memory. It reads the
tensors it was captured with — write each new frame into them in place — and every
replay returns the same output tensor, overwritten.
"""

from __future__ import annotations

import torch

from torchpt.denoise import functional as Fn
from torchpt.denoise import triton_atrous as T
from torchpt.denoise.settings import RAW_DEFAULTS
from torchpt.errors import ConfigError

__all__ = ["AtrousGraph", "atrous_graph"]


class AtrousGraph:
    """One :func:`~torchpt.denoise.atrous` call on fixed CUDA tensors, replayed as a graph.

    Build it with :func:`atrous_graph` (or :meth:`ATrous.graph
    <torchpt.denoise.ATrous.graph>`, :meth:`LearnedATrous.graph
    <torchpt.denoise.LearnedATrous.graph>`). Calling it re-runs the filter on whatever
    :attr:`color`, :attr:`normal`, :attr:`position` (and :attr:`albedo`) hold now and
    returns :attr:`output` (B×3×H×W in the colour's dtype): the same tensor each time,
    so ``clone()`` it to keep a frame. Nothing syncs with the host; the count of
    non-finite colour pixels of the last replay is the device tensor :attr:`nonfinite`
    (no warning is issued: reading it would sync).

    φ's given as tensors are read at every replay, so updating them in place (an
    optimiser step on an :class:`~torchpt.denoise.ATrous`) takes effect; shapes, dtypes,
    strides, L and numeric φ's are fixed at capture.
    """

    def __init__(self, graph: "torch.cuda.CUDAGraph", inputs: dict[str, torch.Tensor | None],
                 outputs: list[torch.Tensor], nonfinite: torch.Tensor | None, keep: tuple) -> None:
        self._graph = graph
        self.color: torch.Tensor = inputs["color"]  # type: ignore[assignment]
        self.normal: torch.Tensor = inputs["normal"]  # type: ignore[assignment]
        self.position: torch.Tensor = inputs["position"]  # type: ignore[assignment]
        self.albedo: torch.Tensor | None = inputs["albedo"]
        #: [c_1 … c_L] with ``return_levels``, else [c_L]; overwritten by each replay.
        self.levels: list[torch.Tensor] = outputs
        #: int32 device tensor of shape (1,): non-finite colour pixels of the last replay
        #: (None for a learned model's graph, which does not count them).
        self.nonfinite = nonfinite
        self._keep = keep  # tensors the captured kernels read (φ tables)

    @property
    def output(self) -> torch.Tensor:
        """c_L, B×3×H×W: the tensor every replay writes."""
        return self.levels[-1]

    def __call__(self) -> torch.Tensor:
        self._graph.replay()
        return self.levels[-1]

    def __repr__(self) -> str:
        b, _, h, w = self.color.shape
        return f"AtrousGraph(B={b}, H={h}, W={w}, levels={len(self.levels)}, dtype={self.color.dtype})"


def atrous_graph(
    color: torch.Tensor,
    normal: torch.Tensor,
    position: torch.Tensor,
    *,
    albedo: torch.Tensor | None = None,
    levels: int | None = None,
    filter_size: int | None = None,
    phi_color: float | torch.Tensor = RAW_DEFAULTS["phi_color"],
    phi_normal: float | torch.Tensor = RAW_DEFAULTS["phi_normal"],
    phi_position: float | torch.Tensor = RAW_DEFAULTS["phi_position"],
    color_decay: float = 0.5,
    albedo_eps: float = 1e-3,
    return_levels: bool = False,
) -> AtrousGraph:
    """Capture :func:`~torchpt.denoise.atrous` with ``features="raw"`` on these tensors as a
    CUDA graph.

    Arguments as in :func:`~torchpt.denoise.atrous` (its fused path: CUDA tensors,
    3-channel colour, normal and position, no variance, no gradient), for the raw
    formula: the φ's are in the inputs' units (defaults: the raw ones). The filter runs
    twice while capturing (to compile the kernels and settle the allocator), so the
    tensors should already hold a frame; :attr:`AtrousGraph.output` then holds its result.

    Example::

        g = atrous_graph(color, normal, position, albedo=albedo)
        for frame in frames:
            color.copy_(frame.color)  # ... and the guides, in place
            show(g())
    """
    levels, color_decay = Fn.check_call(
        color, normal, position, albedo, None, levels, filter_size, color_decay,
        phi_color=phi_color, phi_normal=phi_normal, phi_position=phi_position,
    )  # fmt: skip
    check_fused(color, normal, position, albedo, levels,
                {"phi_color": phi_color, "phi_normal": phi_normal, "phi_position": phi_position})
    phis = (phi_color, phi_normal, phi_position)
    return capture(color, normal, position, albedo, lambda: phis, levels, color_decay, albedo_eps, return_levels)


def check_fused(color, normal, position, albedo, levels: int, phis: dict) -> None:
    """What a captured graph needs beyond :func:`atrous`' checks, as ConfigErrors."""
    for name, p in phis.items():
        if isinstance(p, torch.Tensor) and p.device != color.device:
            raise ConfigError(f"atrous_graph: {name} is on {p.device}, the images on {color.device}; "
                              "a captured graph reads tensor φ's in place, so they must be on the same device")
    if not (color.is_cuda and normal.is_cuda and position.is_cuda and (albedo is None or albedo.is_cuda)):
        raise ConfigError("atrous_graph needs CUDA tensors (color, normal, position and albedo); use atrous() elsewhere")
    if color.shape[1] != 3 or normal.shape[1] != 3 or position.shape[1] != 3:
        raise ConfigError(
            "atrous_graph covers 3-channel colour, normal and position, got "
            f"{color.shape[1]}, {normal.shape[1]} and {position.shape[1]} channels; use atrous()"
        )
    if levels == 0:
        raise ConfigError("atrous_graph needs levels >= 1")
    if not T.available():
        raise ConfigError("atrous_graph needs triton, which is not importable")


def capture(color, normal, position, albedo, phis, levels: int, color_decay: float, albedo_eps: float,
            return_levels: bool) -> AtrousGraph:
    """Capture the fused filter on checked arguments; ``phis()`` gives (φ_c, φ_n, φ_x) and
    runs inside the graph, so the device ops that form tensor φ's (an ATrous' exp of its
    log-φ's) are replayed too."""

    def run():
        coef = T.coefficients(*phis(), color_decay, levels, color.device)
        outs, cnt = T.atrous_fused(color, normal, position, albedo, coef, albedo_eps=albedo_eps,
                                   return_levels=return_levels, count=True)
        return outs, cnt.tensor, (coef.table,)

    return capture_run(run, color, normal, position, albedo)


def capture_run(run, color, normal, position, albedo) -> AtrousGraph:
    """Capture ``run()`` — (outputs [c_1 … c_L] or [c_L], the non-finite count as a device
    tensor or None, tensors the kernels read) — as a CUDA graph on these input tensors. It
    runs twice first on a side stream (compiling the kernels, settling the allocator)."""
    with torch.no_grad(), torch.cuda.device(color.device):
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(2):
                run()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            outs, cnt, keep = run()
        graph.replay()
    inputs = {"color": color, "normal": normal, "position": position, "albedo": albedo}
    return AtrousGraph(graph, inputs, outs, cnt, keep=keep)
