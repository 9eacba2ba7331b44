"""The random streams: the hash, and the stratified (scrambled Sobol) sampler."""

import math

import pytest
import torch

import torchpt
from torchpt.config import ConfigError, RenderSettings
from torchpt.sampling import mul32, hash32, owen_scramble32, pixel_key, reverse_bits32, stratified_pair
from scenes_for_tests import cornell


def test_mul32_is_the_exact_product_mod_2_32():
    # On int32 bit patterns: the product must wrap to exactly the low 32 bits.
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 2**32, (3000,), generator=g)
    x[:3] = torch.tensor([0, 2**32 - 1, 2**31])
    for c in (0x7FEB352D, 0x846CA68B, 0xFFFFFFFF, 3):
        ref = [(int(a) * c) % 2**32 for a in x]
        got = mul32(x.to(torch.int32), c)
        assert got.dtype == torch.int32
        assert (got.to(torch.int64) & 0xFFFFFFFF).tolist() == ref, hex(c)


def test_hash32_matches_a_pure_python_lowbias32():
    def ref(v):
        v ^= v >> 16
        v = (v * 0x7FEB352D) & 0xFFFFFFFF
        v ^= v >> 15
        v = (v * 0x846CA68B) & 0xFFFFFFFF
        return v ^ (v >> 16)

    x = torch.randint(0, 2**32, (500,), generator=torch.Generator().manual_seed(1))
    assert hash32(x).tolist() == [ref(int(v)) for v in x]


def test_bit_reversal_and_the_reversed_sobol_tables_match_pure_python():
    from torchpt.sampling import sobol1

    x = torch.randint(0, 2**32, (2000,), generator=torch.Generator().manual_seed(3))
    x[:3] = torch.tensor([0, 2**32 - 1, 0x80000001])
    rev = [int(f"{int(v):032b}"[::-1], 2) for v in x]
    assert reverse_bits32(x).tolist() == rev
    assert reverse_bits32(x.reshape(40, 50)).reshape(-1).tolist() == rev
    # Sobol dimension 1 from its direction numbers, bit by bit, and reversed.
    v = [1 << 31]
    for _ in range(31):
        v.append(v[-1] ^ (v[-1] >> 1))
    ref = []
    for i in x.tolist():
        acc = 0
        for bit in range(32):
            if (i >> bit) & 1:
                acc ^= v[bit]
        ref.append(acc)
    x32 = x.to(torch.int32)
    assert (sobol1(x32).to(torch.int64) & 0xFFFFFFFF).tolist() == ref
    assert (sobol1(x32, reversed_bits=True).to(torch.int64) & 0xFFFFFFFF).tolist() == [
        int(f"{r:032b}"[::-1], 2) for r in ref]


def test_bit_reversal_and_scramble_are_bijections():
    x = torch.randint(0, 2**32, (4096,), generator=torch.Generator().manual_seed(2))
    assert torch.equal(reverse_bits32(reverse_bits32(x)), x)
    assert int(reverse_bits32(torch.tensor([1]))[0]) == 1 << 31
    seed = torch.full_like(x, 0x1234567)
    v = torch.arange(1 << 12) << 20  # every 12-bit prefix once
    assert torch.unique(owen_scramble32(v, seed[: v.numel()]) >> 20).numel() == 1 << 12


@pytest.mark.parametrize("k", [2, 5, 8])
@pytest.mark.parametrize("block", [0, 1, 3])
def test_every_aligned_power_of_two_block_of_samples_is_a_0_k_2_net(k, block):
    """In each pixel, samples [b 2^k, (b+1) 2^k) put exactly one point in every
    elementary interval of area 2^-k (all 2^a x 2^(k-a) grids)."""
    n = 1 << k
    for px in (0, 17, 123456):
        xy = stratified_pair(torch.arange(block * n, (block + 1) * n), pixel_key(3, torch.full((n,), px)), 99)
        assert ((xy >= 0) & (xy < 1)).all()
        for a in range(k + 1):
            cell = (xy[:, 0] * (1 << a)).long() * (1 << (k - a)) + (xy[:, 1] * (1 << (k - a))).long()
            assert int(torch.bincount(cell, minlength=n).max()) == 1, (px, a)


def test_stratified_pairs_are_uniform_and_uncorrelated_across_pixels_and_pairs():
    # Sample 0 of many pixels: uniform marginals (chi-square over 16 bins) and two pairs
    # of the same pixel uncorrelated.
    n = 200_000
    key = pixel_key(5, torch.arange(n))
    a = stratified_pair(torch.zeros(n, dtype=torch.int64), key, 1)
    b = stratified_pair(torch.zeros(n, dtype=torch.int64), key, 2)
    for col in (a[:, 0], a[:, 1], b[:, 0]):
        counts = torch.bincount((col * 16).long(), minlength=16).double()
        chi2 = float(((counts - n / 16) ** 2 / (n / 16)).sum())
        assert chi2 < 45.0  # 15 dof: p < 1e-4
    corr = torch.corrcoef(torch.stack([a[:, 0], b[:, 0], a[:, 1], b[:, 1]]))
    assert float((corr - torch.eye(4)).abs().max()) < 0.02


def test_sobol_sampler_is_unbiased_and_less_noisy_than_independent():
    scene = cornell(16, 16, depth=4)
    runs = {s: [torchpt.render(scene, spp=16, seed=seed, settings=RenderSettings(sampler=s)).color
                for seed in range(8)] for s in ("sobol", "independent")}
    ref = torchpt.render(scene, spp=512, seed=999, settings=RenderSettings(sampler="independent")).color
    err = {s: torch.stack([((x - ref) ** 2).mean() for x in xs]) for s, xs in runs.items()}
    means = {s: torch.stack(xs).mean(0) for s, xs in runs.items()}
    # Unbiased: the mean over seeds agrees with the reference within its noise.
    for s, m in means.items():
        se = torch.stack(runs[s]).std(0) / math.sqrt(8)
        z = ((m - ref) / (se + 1e-3)).mean()
        assert abs(float(z)) < 1.0, s
    assert float(err["sobol"].mean()) < float(err["independent"].mean())


def test_unknown_sampler_is_a_config_error():
    with pytest.raises(ConfigError, match="sampler"):
        RenderSettings(sampler="halton").validate()


def test_stratified_pairs_compile_once_across_batch_sizes():
    """A batch of exactly 2^16 rows (the CPU's first batch) must not be taken for the
    size of a lookup table by compile's dynamic shapes: one graph serves every size."""
    from torchpt.sampling import stratified_pixel_pairs

    graphs = []

    def counting_backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    torch._dynamo.reset()
    seed, salts = torch.tensor([3], dtype=torch.int32), torch.tensor([11, 22, 33], dtype=torch.int32)
    fused = torch.compile(stratified_pixel_pairs, backend=counting_backend, dynamic=True)
    for n in (1 << 16, 1 << 17, 70001):
        sample, pixel = torch.arange(n) % 7, torch.arange(n) // 7
        stratified_pixel_pairs(sample, pixel, seed, salts)  # the tables exist before tracing
        assert torch.equal(fused(sample, pixel, seed, salts), stratified_pixel_pairs(sample, pixel, seed, salts))
    assert len(graphs) == 1
