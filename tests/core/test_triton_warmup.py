"""The background compiles of torchpt/triton_warmup.py: nothing off CUDA, one per key and
device on it, and what each took."""

import os

import pytest
import torch

from torchpt import triton_warmup


def test_nothing_compiles_off_cuda():
    calls = []
    assert triton_warmup.precompile(("test-kernel",), "cpu", lambda: calls.append(1)) is None
    triton_warmup.wait(None)  # a launch off CUDA waits for nothing
    assert calls == []


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_one_compile_per_key_and_device_and_its_steps():
    calls = []
    fut = triton_warmup.precompile(("test-ok",), "cuda", lambda: calls.append(1))
    assert triton_warmup.precompile(("test-ok",), "cuda", lambda: calls.append(1)) is fut
    triton_warmup.wait(fut)
    t = fut.result()
    assert calls == [1] and t["kernel"] == "test-ok" and t["compile_s"] >= 0 and t["waited_s"] >= 0
    failed = triton_warmup.precompile(("test-fails",), "cuda", lambda: 1 / 0)
    triton_warmup.wait(failed)  # returns: the failure is the launch's to report
    assert isinstance(failed.exception(), ZeroDivisionError)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_forked_child_waits_on_none_of_its_parents_threads():
    # A parent's compile (a future its thread would complete) and its installation hash
    # (a held lock) are gone in a child: the child must compile and hash afresh rather
    # than wait forever.
    from concurrent.futures import Future

    pending = Future()
    with triton_warmup._lock:
        triton_warmup._futures[("test-pending", 0)] = pending
    try:
        with triton_warmup._hash_lock:
            pid = os.fork()
            if pid == 0:  # the child
                ok = (triton_warmup._futures == {} and triton_warmup._hash_lock.acquire(timeout=2)
                      and triton_warmup._lock.acquire(timeout=2))
                os._exit(0 if ok else 1)
            _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0
    finally:
        with triton_warmup._lock:
            triton_warmup._futures.pop(("test-pending", 0), None)
