"""C kernels built on the user's machine: a C source beside its Python module, compiled
once with the system's compiler and called through ctypes on row ranges in threads.

The CPU fast paths that torch cannot fuse cheaply use it: the denoiser's level
(:mod:`torchpt.denoise.cpu_level`), the sampler's integer hashing
(:mod:`torchpt.sampling_cpu`), the sphere tests (:mod:`torchpt.geometry.spheres`), the
diffuse bounce with light sampling (:mod:`torchpt.fused.diffuse_nee`) and the Embree
queries (:mod:`torchpt.geometry.embree`, linked against libembree4).
Why C and not ``torch.compile``: inductor takes seconds to minutes of CPU to compile what
these files build in about a second, and eager torch pays a whole pass over memory per
operation.

A library lives in the user's cache (``$XDG_CACHE_HOME/torchpt/kernels``, default
``~/.cache/torchpt/kernels``), named by a hash of its source, the compiler's version, the
flags and the CPU's model and flags, and is written atomically, so processes building it
at once never load a half-written file. Where no compiler works (none installed, a
read-only cache), :meth:`CLibrary.available` is False, warns once with the reason, and the
caller runs its torch reference.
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
from typing import Callable

import torch

__all__ = ["CLibrary", "cache_dir", "run_row_ranges", "thread_pool"]

# -O3 vectorises the loops (-fno-trapping-math lets float selects be if-converted); FMA
# contraction is allowed; no -ffast-math, which would drop inf and NaN handling.
FLAGS = ("-O3", "-march=native", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math", "-shared", "-fPIC")
_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}
_POOL_LOCK = threading.Lock()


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


def c_compiler() -> str | None:
    """The C compiler the kernels are built with ($CC, cc, gcc or clang on PATH), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


class CLibrary:
    """The shared library of ``source``, built on first use.

    ``name``: the cached file's prefix; ``what``: how the warning names it ("the
    denoiser's C level"); ``fallback``: what runs instead, for the same warning;
    ``declare(lib)`` sets the ctypes signatures of its functions. ``link()``: the shared
    libraries to link against (paths; raises RuntimeError, saying why, where one is
    missing), found at the first use; each library's directory goes on the rpath.
    """

    def __init__(self, source: Path, name: str, what: str, fallback: str,
                 declare: Callable[[ctypes.CDLL], None], link: Callable[[], list[str]] | None = None) -> None:
        self.source, self.name, self.what, self.fallback, self.declare = Path(source), name, what, fallback, declare
        self.link = link
        self._lib: ctypes.CDLL | None = None
        self._why: str | None = None
        self._tried = self._warned = False
        self._lock = threading.Lock()

    def _build(self) -> ctypes.CDLL:
        cc = c_compiler()
        if cc is None:
            raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
        try:
            version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
        except (OSError, subprocess.SubprocessError) as e:
            raise RuntimeError(f"{cc} --version failed: {e}") from None
        src = self.source.read_bytes()
        libs = [str(Path(p).resolve()) for p in (self.link() if self.link else [])]
        link = [a for p in libs for a in (p, f"-Wl,-rpath,{Path(p).parent}")]
        key = hashlib.sha256(src + repr((FLAGS, version, _cpu_signature(), libs)).encode()).hexdigest()[:20]
        out = cache_dir() / f"{self.name}_{key}.so"
        if not out.is_file():
            out.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
            os.close(fd)
            try:
                r = subprocess.run([cc, *FLAGS, "-o", tmp, str(self.source), *link, "-lm"], capture_output=True, text=True,
                                   timeout=300)
                if r.returncode != 0:
                    raise RuntimeError(f"{cc} failed on {self.source.name}: {r.stderr.strip()[-400:]}")
                os.replace(tmp, out)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        lib = ctypes.CDLL(str(out))
        self.declare(lib)
        return lib

    def lib(self) -> ctypes.CDLL | None:
        """The loaded library, or None where it cannot be built."""
        with self._lock:
            if not self._tried:
                self._tried = True
                try:
                    self._lib = self._build()
                except (RuntimeError, OSError) as e:
                    self._why = str(e)
        return self._lib

    def available(self) -> bool:
        """Whether the library can run here (builds it on the first call; where it cannot,
        the first call warns once, naming the reason)."""
        ok = self.lib() is not None
        if not ok and not self._warned:
            self._warned = True
            warnings.warn(f"torchpt: {self.what} is unavailable ({self._why}); {self.fallback}", RuntimeWarning,
                          stacklevel=3)
        return ok

    def unavailable_reason(self) -> str | None:
        """Why :meth:`available` is False (None when it is True)."""
        return None if self.available() else self._why


# Ranges per thread in run_row_ranges: enough to even out rows of unequal cost, few
# enough that the per-call cost (~10 us) stays small.
RANGES_PER_THREAD = 8


def thread_pool(n: int) -> ThreadPoolExecutor:
    """A pool of ``n`` threads for work that releases the GIL (C through ctypes, Embree),
    one per size and process: a forked child inherits the parent's pool objects but none
    of their threads, and would wait on them for ever."""
    key = (os.getpid(), n)
    with _POOL_LOCK:
        if key not in _POOLS:
            _POOLS[key] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="torchpt-native")
        return _POOLS[key]


def run_row_ranges(run: Callable[[int, int], int], rows: int, min_rows: int = 1) -> list[int]:
    """``run(r0, r1)`` over ``[0, rows)`` split into contiguous ranges, on as many threads
    as torch uses (``torch.get_num_threads()``) but at least ``min_rows`` rows a thread;
    ctypes releases the GIL, so the ranges run at once. There are several ranges per thread,
    taken in turn as threads come free: rows differ in cost (a ray that misses against
    one that enters a dense mesh) and a core may be busy with another process, so one
    fixed range per thread would leave the others idle at the end. The return codes,
    in row order."""
    threads = max(1, min(torch.get_num_threads(), rows // max(1, min_rows)))
    if threads == 1:
        return [run(0, rows)]
    n = RANGES_PER_THREAD * threads
    bounds = [rows * k // n for k in range(n + 1)]
    return list(thread_pool(threads).map(lambda k: run(bounds[k], bounds[k + 1]), range(n)))
