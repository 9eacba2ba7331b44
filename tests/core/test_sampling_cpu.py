"""The sampler's C kernels (torchpt/sampling_cpu.c) give the torch reference's numbers
bit for bit, and a render on the CPU is the same image with or without them (to the
rounding of the sphere tests, which are in C too)."""

import pytest
import torch

from torchpt import sampling, sampling_cpu
from torchpt.sampling import SampleStream
from tests.forking import in_forked_child
from tests.no_compiler import run_python

pytestmark = pytest.mark.skipif(not sampling_cpu.available(), reason="no C compiler for the sampler's kernels")

def _ints(n, lo, hi, seed, dtype=torch.int64):
    return torch.randint(lo, hi, (n,), generator=torch.Generator().manual_seed(seed), dtype=dtype)


@pytest.mark.parametrize("n", [0, 1, 37, 70000])  # 70 000 rows: split over threads
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("dims", [1, 4, 7])
def test_the_hash_is_the_references(n, dtype, dims):
    # Keys, salts and the dimensions' salts are any int32 patterns.
    key = _ints(n, -2**31, 2**31 - 1, n + dims, torch.int32)
    for trial in range(3):
        salt = _ints(1, -2**31, 2**31 - 1, 10 + trial, torch.int32)
        ds = _ints(dims, -2**31, 2**31 - 1, 20 + trial, torch.int32)
        want = sampling.uniform_from_key(key, salt, ds, dtype)
        got = sampling_cpu.uniform_from_key(key, salt, ds, dtype)
        assert got.dtype == dtype and got.shape == (n, dims)
        assert torch.equal(got, want), (trial, (got != want).sum())


@pytest.mark.parametrize("n", [0, 1, 37, 70000])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32])
def test_the_stratified_pairs_are_the_references(n, dtype, index_dtype):
    # Sample indices past 2^31 and pixels past 2^32 keep their low 32 bits, as the
    # reference's int32 cast does.
    sample = _ints(n, 0, 2**31 - 1 if index_dtype == torch.int32 else 2**40, 1 + n, index_dtype)
    pixel = _ints(n, 0, 2**31 - 1 if index_dtype == torch.int32 else 2**36, 2 + n, index_dtype)
    for seed in (0, 7, -2**31):
        for salts in ([5], [0x68E31DA4, -1, 3]):
            sb, pb = torch.tensor([seed], dtype=torch.int32), torch.tensor(salts, dtype=torch.int32)
            want = sampling.stratified_pixel_pairs(sample, pixel, sb, pb, dtype)
            got = sampling_cpu.stratified_pixel_pairs(sample, pixel, sb, pb, dtype)
            assert got.dtype == dtype and got.shape == (n, len(salts), 2)
            assert torch.equal(got, want), (seed, salts, (got != want).sum())


def test_a_stream_draws_the_same_numbers_and_they_are_uniform():
    sample, pixel = _ints(20000, 0, 4096, 3), _ints(20000, 0, 1 << 20, 4)
    strata = {0: ((0, 1), (2, 3)), 1: ((1, 2), (5, 6), (0, 4))}
    for seed in (0, 2**31 + 5):
        ref = SampleStream(seed, sample, pixel, strata=strata)
        fast = SampleStream(seed, sample, pixel, strata=strata, functions=sampling_cpu.FUNCTIONS)
        for bounce, dims in ((0, 4), (1, 7), (3, 7)):
            u = fast.uniform(bounce, dims)
            assert torch.equal(u, ref.uniform(bounce, dims)), (seed, bounce, dims)
    assert 0.0 <= float(u.min()) and float(u.max()) < 1.0 and abs(float(u.mean()) - 0.5) < 0.01


def test_other_dtypes_go_to_the_reference():
    key = _ints(10, 0, 1000, 5, torch.int32)
    salt, ds = torch.tensor([9], dtype=torch.int32), torch.tensor([1, -7, 123456], dtype=torch.int32)
    got = sampling_cpu.uniform_from_key(key, salt, ds, torch.float16)
    assert got.dtype == torch.float16 and torch.equal(got, sampling.uniform_from_key(key, salt, ds, torch.float16))


def _image_sum_code() -> str:
    return ("import torch, torchpt\n"
            "from torchpt import sampling_cpu\n"
            "s = torchpt.load_scene('cornell-spheres'); s.camera.width = s.camera.height = 24\n"
            # One accelerator in both runs (Embree's queries need the compiler too).
            "r = torchpt.render(s, spp=8, seed=3, device='cpu', settings={'accel': 'torch'})\n"
            "print(sampling_cpu.available()); print(repr(float(r.color.double().sum())))\n")


def test_without_a_compiler_the_tracer_draws_with_the_reference_and_renders_the_same_image(tmp_path):
    (ok_here, sum_here), _ = run_python(_image_sum_code(), tmp_path / "with", compiler=True)
    (ok_none, sum_none), stderr = run_python(_image_sum_code(), tmp_path / "without")
    assert ok_here == "True" and ok_none == "False"
    # The same random numbers, so the same image but for the sphere tests' rounding (C
    # here, torch without a compiler); other seeds move the sum by 0.6-2.4 %.
    assert float(sum_here) > 0 and abs(float(sum_here) / float(sum_none) - 1) < 1e-5
    assert stderr.count("sampler's C kernel library is unavailable") == 1, stderr


def test_a_forked_child_draws_on_its_own_threads():
    # The parent's thread pool has no threads in a forked child: the child must not wait
    # on it. The child does no torch work of its own (a multi-threaded torch op in a
    # forked child can hang in OpenMP, which is torch's, not this module's); the
    # numbers come back as bytes.
    key = _ints(70000, -2**31, 2**31 - 1, 9, torch.int32)
    salt, ds = torch.tensor([3], dtype=torch.int32), torch.tensor([1, 2, 3], dtype=torch.int32)
    want = sampling_cpu.uniform_from_key(key, salt, ds)  # the parent's pool now has threads
    got = in_forked_child(lambda: sampling_cpu.uniform_from_key(key, salt, ds).numpy().tobytes())
    assert got == want.numpy().tobytes()
