"""The CPU fast path of one À-Trous level: ``cpu_level.c``, built once per machine with
the system's C compiler and called through ctypes on row ranges in parallel threads.

:func:`atrous_level` (the torch reference) calls :func:`level` when the filter runs on
the CPU without autograd in float32. The C source computes the same sums as the
reference (its header states the formula); images agree to float32 rounding
(``tests/denoise/test_cpu_level.py``). Why C and not torch.compile: inductor took longer
than 14 CPU-minutes to compile one default call, while this file builds in about a
second; and eager torch pays a whole-image pass per channel and tap.

The shared library lives in the user's cache (``$XDG_CACHE_HOME/torchpt/kernels``,
default ``~/.cache/torchpt/kernels``), named by a hash of the source, the compiler's
version, the flags and the CPU's model and flags, and is written atomically, so
processes building it at once never load a half-written file. Where no compiler works
(none installed, a read-only cache), :func:`available` is False and the reference runs;
the reason is in :func:`unavailable_reason`.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

__all__ = ["available", "unavailable_reason", "level", "SOURCE", "cache_dir"]

SOURCE = Path(__file__).with_name("cpu_level.c")
# -O3 vectorises the x loops (-fno-trapping-math lets the float selects of exp_neg be
# if-converted); FMA contraction is allowed (the reference's rounding is not reproduced
# bit for bit anyway); no -ffast-math, which would drop the inf handling.
_FLAGS = ("-O3", "-march=native", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math", "-shared", "-fPIC")
_STATE: dict[str, object] = {}
_LOCK = threading.Lock()
_POOL: dict[int, ThreadPoolExecutor] = {}


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "torchpt" / "kernels"


def _cpu_signature() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return platform.processor() or platform.machine()
    keep = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))][:2]
    return platform.machine() + "\n" + "\n".join(keep)


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _build() -> ctypes.CDLL:
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as e:
        raise RuntimeError(f"{cc} --version failed: {e}") from None
    src = SOURCE.read_bytes()
    key = hashlib.sha256(src + repr((_FLAGS, version, _cpu_signature())).encode()).hexdigest()[:20]
    out = cache_dir() / f"atrous_level_{key}.so"
    if not out.is_file():
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
        os.close(fd)
        try:
            r = subprocess.run([cc, *_FLAGS, "-o", tmp, str(SOURCE), "-lm"], capture_output=True, text=True,
                               timeout=300)
            if r.returncode != 0:
                raise RuntimeError(f"{cc} failed on {SOURCE.name}: {r.stderr.strip()[-400:]}")
            os.replace(tmp, out)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    lib = ctypes.CDLL(str(out))
    fn = lib.atrous_level_rows
    i, p = ctypes.c_int, ctypes.c_void_p
    fn.argtypes = [i, i, i, i, i, i, i, p, i, p, i, p, p, i, p, i, i, p, p, ctypes.c_float, p, p, p, p, p]
    fn.restype = ctypes.c_int
    return lib


def _library() -> ctypes.CDLL | None:
    with _LOCK:
        if "lib" not in _STATE:
            try:
                _STATE["lib"] = _build()
            except (RuntimeError, OSError) as e:
                _STATE["lib"] = None
                _STATE["why"] = str(e)
    return _STATE["lib"]  # type: ignore[return-value]


def available() -> bool:
    """Whether the C level can run here (builds it on the first call; where it cannot,
    the first call warns once, naming the reason)."""
    ok = _library() is not None
    if not ok and not _STATE.get("warned"):
        _STATE["warned"] = True
        warnings.warn(f"torchpt: the denoiser's C level is unavailable ({_STATE.get('why')}); the torch reference "
                      "filters on the CPU instead, several times slower", RuntimeWarning, stacklevel=2)
    return ok


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return None if available() else str(_STATE.get("why"))


def _pool(n: int) -> ThreadPoolExecutor:
    with _LOCK:
        if n not in _POOL:
            _POOL[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="torchpt-atrous")
        return _POOL[n]


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def level(color: torch.Tensor, feat: torch.Tensor, step: int, *, groups: tuple[int, ...] | None = None,
          factor: torch.Tensor | None = None, planes: tuple[int, ...] | None = None, cmode: int = 0,
          cfeat: torch.Tensor | None = None, cfactor: torch.Tensor | None = None, cscale: float = 1.0,
          mask: torch.Tensor | None = None,
          variance: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One level (the formula of ``cpu_level.c``'s header) on float32 CPU tensors.

    color B×C×H×W (C ≤ 4); feat B×F×H×W, its channels in contiguous ``groups`` (sizes,
    at most 3; default one group); factor B×P×H×W or None, group g weighed by its plane
    ``planes[g]`` (default g); cmode 0 (no separate colour term), 1 (squared distance of
    ``cfeat``) or 2 (L1 distance of ``cfeat``, one channel), times ``cscale`` and
    ``cfactor`` B×1×H×W where given; mask and variance B×1×H×W or None. Returns (c_{i+1}, Σ w, propagated
    variance or None), as :func:`~torchpt.denoise.level.atrous_level`.
    """
    lib = _library()
    if lib is None:
        raise RuntimeError(f"the C À-Trous level is not available: {_STATE.get('why')}")
    b, nc, h, w = color.shape
    ts = [t.contiguous() if t is not None else None for t in (color, feat, factor, cfeat, cfactor, mask, variance)]
    color, feat, factor, cfeat, cfactor, mask, variance = ts
    nf = feat.shape[1]
    groups = tuple(groups or (nf,))
    planes = tuple(planes or range(len(groups)))
    gs = (ctypes.c_int32 * len(groups))(*groups)
    gp = (ctypes.c_int32 * len(planes))(*planes)
    ngf = factor.shape[1] if factor is not None else 0
    ncf = cfeat.shape[1] if cfeat is not None else 0
    out = torch.empty_like(color)
    den = torch.empty(b, 1, h, w, dtype=color.dtype)
    vout = torch.empty(b, 1, h, w, dtype=color.dtype) if variance is not None else None
    rows = b * h
    n = max(1, min(torch.get_num_threads(), rows))
    bounds = [rows * k // n for k in range(n + 1)]
    head = (b, h, w, int(step))
    tail = (nc, _ptr(color), nf, _ptr(feat), len(groups), ctypes.cast(gs, ctypes.c_void_p), _ptr(factor), ngf,
            ctypes.cast(gp, ctypes.c_void_p), cmode, ncf, _ptr(cfeat), _ptr(cfactor), float(cscale), _ptr(mask),
            _ptr(variance),
            _ptr(out), _ptr(den), _ptr(vout))

    def run(k: int) -> int:
        return lib.atrous_level_rows(*head, bounds[k], bounds[k + 1], *tail)

    codes = [run(0)] if n == 1 else list(_pool(n).map(run, range(n)))
    if 2 in codes:
        raise ValueError(f"the C À-Trous level takes at most 4 colour channels and 3 feature groups summing to the "
                         f"feature count; got {nc} colour channels, groups {groups} of {nf} features")
    if any(codes):
        raise MemoryError("the C À-Trous level could not allocate its scratch rows")
    return out, den, vout
