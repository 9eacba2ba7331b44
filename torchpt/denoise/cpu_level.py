"""The CPU fast path of one À-Trous level: ``cpu_level.c``, built once per machine with
the system's C compiler (:class:`torchpt.native.CLibrary`) and called through ctypes on
row ranges in parallel threads.

:func:`atrous_level` (the torch reference) calls :func:`level` when the filter runs on
the CPU without autograd in float32. The C source computes the same sums as the
reference (its header states the formula); images agree to float32 rounding
(``tests/denoise/test_cpu_level.py``). Why C and not torch.compile: inductor took longer
than 14 CPU-minutes to compile one default call, while this file builds in about a
second; and eager torch pays a whole-image pass per channel and tap. Where no compiler
works, :func:`available` is False and the reference runs; the reason is in
:func:`unavailable_reason`.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch

from torchpt.native import CLibrary, cache_dir, run_row_ranges

__all__ = ["available", "unavailable_reason", "level", "SOURCE", "cache_dir"]

SOURCE = Path(__file__).with_name("cpu_level.c")


def _declare(lib: ctypes.CDLL) -> None:
    fn = lib.atrous_level_rows
    i, p = ctypes.c_int, ctypes.c_void_p
    fn.argtypes = [i, i, i, i, i, i, i, p, i, p, i, p, p, p, i, p, i, i, p, p, ctypes.c_float, p, p, p, p, p]
    fn.restype = ctypes.c_int


_LIBRARY = CLibrary(SOURCE, "atrous_level", "the denoiser's C level",
                    "the torch reference filters on the CPU instead, several times slower", _declare)


def available() -> bool:
    """Whether the C level can run here (builds it on the first call; where it cannot,
    the first call warns once, naming the reason)."""
    return _LIBRARY.available()


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return _LIBRARY.unavailable_reason()


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def level(color: torch.Tensor, feat: torch.Tensor, step: int, *, groups: tuple[int, ...] | None = None,
          scales: tuple[float, ...] | None = None, factor: torch.Tensor | None = None,
          planes: tuple[int, ...] | None = None, cmode: int = 0,
          cfeat: torch.Tensor | None = None, cfactor: torch.Tensor | None = None, cscale: float = 1.0,
          mask: torch.Tensor | None = None,
          variance: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One level (the formula of ``cpu_level.c``'s header) on float32 CPU tensors.

    color B×C×H×W (C ≤ 4); feat B×F×H×W, its channels in contiguous ``groups`` (sizes,
    at most 3; default one group), group g's squared distance times ``scales[g]`` (default
    1) and, with factor B×P×H×W, by its plane ``planes[g]`` (default g); cmode 0 (no
    separate colour term), 1 (squared distance of ``cfeat``) or 2 (L1 distance of ``cfeat``, one channel), times ``cscale`` and
    ``cfactor`` B×1×H×W where given; mask and variance B×1×H×W or None. Returns (c_{i+1}, Σ w, propagated
    variance or None), as :func:`~torchpt.denoise.level.atrous_level`.
    """
    lib = _LIBRARY.lib()
    if lib is None:
        raise RuntimeError(f"the C À-Trous level is not available: {_LIBRARY.unavailable_reason()}")
    b, nc, h, w = color.shape
    ts = [t.contiguous() if t is not None else None for t in (color, feat, factor, cfeat, cfactor, mask, variance)]
    color, feat, factor, cfeat, cfactor, mask, variance = ts
    nf = feat.shape[1]
    groups = tuple(groups or (nf,))
    planes = tuple(planes or range(len(groups)))
    gs = (ctypes.c_int32 * len(groups))(*groups)
    gp = (ctypes.c_int32 * len(planes))(*planes)
    gk = (ctypes.c_float * len(groups))(*scales) if scales is not None else None
    if scales is not None and len(scales) != len(groups):
        raise ValueError(f"the C À-Trous level takes one scale per feature group; got {len(scales)} for {groups}")
    ngf = factor.shape[1] if factor is not None else 0
    ncf = cfeat.shape[1] if cfeat is not None else 0
    out = torch.empty_like(color)
    den = torch.empty(b, 1, h, w, dtype=color.dtype)
    vout = torch.empty(b, 1, h, w, dtype=color.dtype) if variance is not None else None
    head = (b, h, w, int(step))
    tail = (nc, _ptr(color), nf, _ptr(feat), len(groups), ctypes.cast(gs, ctypes.c_void_p),
            ctypes.cast(gk, ctypes.c_void_p) if gk is not None else None, _ptr(factor), ngf,
            ctypes.cast(gp, ctypes.c_void_p), cmode, ncf, _ptr(cfeat), _ptr(cfactor), float(cscale), _ptr(mask),
            _ptr(variance),
            _ptr(out), _ptr(den), _ptr(vout))

    codes = run_row_ranges(lambda r0, r1: lib.atrous_level_rows(*head, r0, r1, *tail), b * h)
    if 2 in codes:
        raise ValueError(f"the C À-Trous level takes at most 4 colour channels and 3 feature groups summing to the "
                         f"feature count; got {nc} colour channels, groups {groups} of {nf} features")
    if any(codes):
        raise MemoryError("the C À-Trous level could not allocate its scratch rows")
    return out, den, vout
