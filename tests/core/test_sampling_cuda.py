"""The sampler's Triton kernels (torchpt/sampling_cuda.py) give the torch reference's
numbers bit for bit: here through Triton's CPU interpreter (in a fresh process, as the
interpreter must be on before Triton loads), on a GPU by tests/core/test_cuda.py."""

import pytest

from tests.triton_interpreter import needs_triton, run_interpreted

SCRIPT = r"""
import torch
from torchpt import sampling, sampling_cuda
from torchpt.sampling import SampleStream

def ints(n, lo, hi, seed, dtype=torch.int64):
    return torch.randint(lo, hi, (n,), generator=torch.Generator().manual_seed(seed), dtype=dtype)

for n in (0, 1, 37, 1000):  # not a multiple of the block: masked rows
    for dims in (1, 4, 7, 8, 11):  # one step of dimensions, and two
        key = ints(n, -2**31, 2**31 - 1, n + dims, torch.int32)
        for trial in range(2):
            salt = ints(1, -2**31, 2**31 - 1, 10 + trial, torch.int32)
            ds = ints(dims, -2**31, 2**31 - 1, 20 + trial, torch.int32)
            for dtype in (torch.float32, torch.float64):
                want = sampling.uniform_from_key(key, salt, ds, dtype)
                got = sampling_cuda.uniform_from_key(key, salt, ds, dtype)
                assert got.dtype == dtype and got.shape == (n, dims)
                assert torch.equal(got, want), ("hash", n, dims, trial, dtype, (got != want).sum())
    # Sample indices past 2^31 and pixels past 2^32 keep their low 32 bits.
    sample, pixel = ints(n, 0, 2**40, 1 + n), ints(n, 0, 2**36, 2 + n)
    for seed in (0, 7, -2**31):
        for salts in ([5], [0x68E31DA4, -1, 3]):
            sb, pb = torch.tensor([seed], dtype=torch.int32), torch.tensor(salts, dtype=torch.int32)
            for dtype in (torch.float32, torch.float64):
                want = sampling.stratified_pixel_pairs(sample, pixel, sb, pb, dtype)
                got = sampling_cuda.stratified_pixel_pairs(sample, pixel, sb, pb, dtype)
                assert got.dtype == dtype and got.shape == (n, len(salts), 2)
                assert torch.equal(got, want), ("pairs", n, seed, salts, dtype, (got != want).sum())

sample, pixel = ints(5000, 0, 4096, 3), ints(5000, 0, 1 << 20, 4)
strata = {0: ((0, 1), (2, 3)), 1: ((1, 2), (5, 6), (0, 4))}
for seed in (0, 2**31 + 5):
    ref = SampleStream(seed, sample, pixel, strata=strata)
    fast = SampleStream(seed, sample, pixel, strata=strata, functions=sampling_cuda.FUNCTIONS)
    for bounce, dims in ((0, 4), (1, 7), (3, 7)):
        assert torch.equal(fast.uniform(bounce, dims), ref.uniform(bounce, dims)), (seed, bounce, dims)
    half = torch.arange(0, 5000, 2)
    assert torch.equal(fast.select(half).uniform(1, 7), ref.uniform(1, 7)[half])
print("OK")
"""


@needs_triton
def test_the_kernels_give_the_references_numbers():
    r = run_interpreted(SCRIPT)
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stdout[-2000:] + r.stderr[-4000:]


def test_cpu_tensors_without_the_interpreter_take_the_reference():
    # Outside the interpreter only CUDA tensors reach a kernel: anything else is the
    # reference's own result (a CPU tracer never picks these functions, but a stray call works).
    import torch

    from torchpt import sampling, sampling_cuda

    key = torch.arange(10, dtype=torch.int32)
    salt, ds = torch.tensor([3], dtype=torch.int32), torch.tensor([1, 2], dtype=torch.int32)
    assert torch.equal(sampling_cuda.uniform_from_key(key, salt, ds), sampling.uniform_from_key(key, salt, ds))
