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


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available() or not hasattr(os, "fork"), reason="needs CUDA and fork")
def test_a_forked_child_waits_on_none_of_its_parents_compiles():
    # The parent's compile is still running when it forks; the child has no such thread,
    # so it must get a compile of its own (which fails there: a forked child cannot use
    # CUDA) rather than wait forever on the parent's.
    import threading
    import time

    release = threading.Event()
    parents = triton_warmup.precompile(("test-fork",), "cuda:0", lambda: release.wait(30))
    try:
        pid = os.fork()
        if pid == 0:  # the child: its own future, and wait() returns
            code = 1
            try:
                fut = triton_warmup.precompile(("test-fork",), "cuda:0", lambda: None)
                triton_warmup.wait(fut)
                code = 0 if fut is not parents and fut.done() else 1
            finally:
                os._exit(code)
        deadline = time.monotonic() + 20
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.monotonic() > deadline:
                os.kill(pid, 9)
                os.waitpid(pid, 0)
                pytest.fail("the forked child waited on its parent's compile")
            time.sleep(0.05)
        assert os.waitstatus_to_exitcode(status) == 0
    finally:
        release.set()
        triton_warmup.wait(parents)
