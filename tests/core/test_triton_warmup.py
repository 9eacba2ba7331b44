"""The background compiles of torchpt/triton_warmup.py: one per key and process, and a
failed one left to the launch (which compiles again and raises where it belongs)."""

import threading

import pytest

from torchpt import triton_warmup


def test_one_compile_per_key_and_a_failure_is_left_to_the_launch():
    started = threading.Event()
    calls = []

    def warmup():
        calls.append(1)
        started.set()
        raise RuntimeError("no such kernel")

    key = ("test-kernel", 0, id(calls))
    fut = triton_warmup.precompile(key, 0, warmup)
    assert triton_warmup.precompile(key, 0, warmup) is fut  # the same future: no second compile
    triton_warmup.wait(fut)  # returns: the failure is the launch's to report
    assert fut.exception() is not None
    assert len(calls) <= 1  # (0 where the device step before it failed first)
    assert all(t.get("kernel") != "test-kernel" for t in triton_warmup.times())


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs CUDA")
@pytest.mark.cuda
def test_a_compile_reports_its_steps():
    key = ("test-ok", 0)
    fut = triton_warmup.precompile(key, 0, lambda: None)
    triton_warmup.wait(fut)
    t = fut.result()
    assert t["kernel"] == "test-ok" and t["compile_s"] >= 0 and t["waited_s"] >= 0
