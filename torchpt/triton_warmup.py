"""Triton kernels compiled ahead of their first launch, on background threads.

What a fresh process pays before a kernel's first launch does not depend on the data:
Triton's hash of its own installation (it keys every cache lookup: ~0.5 GB of libtriton
read and hashed, ~0.9 s of CPU, also with a warm cache), its CUDA helper module (a C
compile where the cache lacks it, in a second thread meanwhile) and the compile itself
(about a second of CPU per kernel, mostly MLIR and LLVM, or a load from the disk cache).
Hashing, MLIR and LLVM release the GIL, so the tracer's setup (BVH build, light tables)
and the first batch's camera rays go on meanwhile, and several kernels compile at once.
A launch first waits for its kernel's compile (:func:`wait`) rather than compiling it
again. The threads are not daemons: a process that ends meanwhile waits for the compile
rather than tearing the compiler's libraries down under it.

The installation hash needs neither a GPU nor a kernel, so where torch is a CUDA build
it starts when this module is imported (with the renderer), on a daemon thread: it then
overlaps the rest of the import, the scene's loading and the CUDA context's creation
instead of the first render.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import Future
from typing import Callable

import torch

try:
    import triton
except ImportError:  # pragma: no cover
    triton = None

_futures: dict[tuple, Future] = {}
_lock = threading.Lock()
_hash_lock = threading.Lock()


def _forget_threads_in_child() -> None:
    """A forked child has none of its parent's threads: their futures would never
    complete and their locks never be released, so the child starts afresh."""
    global _futures, _lock, _hash_lock
    _futures, _lock, _hash_lock = {}, threading.Lock(), threading.Lock()


os.register_at_fork(after_in_child=_forget_threads_in_child)


def interpreted() -> bool:
    """Whether Triton runs kernels in its CPU interpreter (its own ``TRITON_INTERPRET``
    knob, as Triton reads it): how the tests check the kernels without a GPU."""
    knobs = getattr(triton, "knobs", None)
    if knobs is None:  # Triton before 3.4 reads the variable itself, at each launch
        return triton is not None and os.environ.get("TRITON_INTERPRET") == "1"
    return bool(knobs.runtime.interpret)


def launches_on(device: torch.device, interpreter_ok: bool = True) -> bool:
    """Whether Triton kernels run on tensors of ``device``: CUDA, or (``interpreter_ok``)
    the CPU under Triton's interpreter."""
    if triton is None:
        return False
    return device.type == "cuda" or (interpreter_ok and device.type == "cpu" and interpreted())


def precompile(key: tuple, device, warmup: Callable[[], None]) -> Future | None:
    """Run ``warmup`` (a kernel's ``warmup(...)`` call with the arguments of its launches)
    on a background thread with CUDA ``device`` current, once per process, ``key`` (the
    kernel's name first, then what selects its variant) and device; the future of its
    completion (its result: the seconds of its steps, see :func:`times`), or None where
    nothing is compiled (no Triton, not CUDA, the interpreter)."""
    dev = torch.device(device)
    if triton is None or dev.type != "cuda" or interpreted():
        return None
    index = dev.index if dev.index is not None else torch.cuda.current_device()
    key = (*key, index)
    with _lock:
        fut = _futures.get(key)
        if fut is None:
            fut = _futures[key] = Future()
            threading.Thread(target=_compile_into, args=(fut, key, index, warmup),
                             name=f"torchpt-triton-compile-{key[0]}").start()
    return fut


def wait(fut: Future | None) -> None:
    """Block until ``fut``'s compile has finished, adding what that took to its
    ``waited_s`` (a failed one is left to the launch, which compiles again and raises)."""
    if fut is None or fut.done():
        return
    t0 = time.perf_counter()
    if fut.exception() is None:
        fut.result()["waited_s"] += time.perf_counter() - t0


def times() -> list[dict]:
    """For each finished :func:`precompile` of this process: its kernel (``kernel``, the
    key's first item), seconds from its start to Triton's installation hash
    (``hash_s``) and to its CUDA helper module (``helper_s``, in parallel), of the
    compile after both (``compile_s``), and how long launches then waited for it
    (``waited_s``; 0 where the setup covered it all)."""
    with _lock:
        futs = list(_futures.values())
    return [f.result() for f in futs if f.done() and f.exception() is None]


def _hash_installation() -> None:
    """Triton's hash of its installation, once per process (Triton memoizes it); a
    Triton without it hashes at its first compile instead."""
    try:
        from triton.runtime.cache import triton_key
    except ImportError:
        return
    with _hash_lock:  # one thread hashes; the others then find Triton's memo
        triton_key()


if triton is not None and torch.version.cuda is not None and not interpreted():
    threading.Thread(target=_hash_installation, name="torchpt-triton-hash", daemon=True).start()


def _compile_into(fut: Future, key: tuple, index: int, warmup: Callable[[], None]) -> None:
    try:
        t0 = time.perf_counter()
        times = {"kernel": key[0]}

        def helper_module():
            try:
                triton.runtime.driver.active.utils
            except Exception:  # (no C compiler, say): the warmup below meets it again and reports it
                return
            times["helper_s"] = time.perf_counter() - t0

        helper = threading.Thread(target=helper_module, name="torchpt-triton-driver")
        helper.start()
        _hash_installation()
        times["hash_s"] = time.perf_counter() - t0
        helper.join()
        t1 = time.perf_counter()
        with torch.cuda.device(index):
            warmup()
        times["compile_s"] = time.perf_counter() - t1
        times["waited_s"] = 0.0
        fut.set_result(times)
    except BaseException as e:  # the launch compiles again and raises it where it belongs
        fut.set_exception(e)
