"""The background compiles of torchpt/triton_warmup.py: nothing off CUDA, one per key and
device on it, and what each took."""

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
