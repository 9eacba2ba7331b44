"""The CUDA fast path of the sampler's integer work: two Triton kernels, the same numbers
bit for bit as the torch reference in :mod:`torchpt.sampling` (and as the CPU's C path).

Eager torch spends ~30 whole-array integer passes on a hash and ~100 on a set of
stratified pairs, each reading and writing every row; here each row's numbers stay in
registers and only the floats are written. :data:`FUNCTIONS` is a
:class:`~torchpt.sampling.SampleFunctions` for a tracer on CUDA, compiled or not; calls
it cannot take (other devices or dtypes) go to the reference. Without Triton,
:func:`available` is False and the tracer keeps :data:`torchpt.sampling.EAGER`.
"""

from __future__ import annotations

import torch

from torchpt import sampling, triton_warmup

try:
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - the reference serves
    triton = None

__all__ = ["available", "uniform_from_key", "stratified_pixel_pairs", "FUNCTIONS"]

BLOCK = 256
_FLOATS = (torch.float32, torch.float64)


def available() -> bool:
    """Whether the kernels can run (Triton imports); they run on CUDA tensors, or on
    CPU tensors under Triton's interpreter (the tests)."""
    return triton is not None


if triton is not None:
    @triton.jit
    def _h32(x):
        # Wellons' lowbias32 on uint32: products wrap, shifts are logical.
        x = x ^ (x >> 16)
        x = x * 0x7FEB352D
        x = x ^ (x >> 15)
        x = x * 0x846CA68B
        return x ^ (x >> 16)

    @triton.jit
    def _rev32(x):
        x = ((x >> 1) & 0x55555555) | ((x & 0x55555555) << 1)
        x = ((x >> 2) & 0x33333333) | ((x & 0x33333333) << 2)
        x = ((x >> 4) & 0x0F0F0F0F) | ((x & 0x0F0F0F0F) << 4)
        x = ((x >> 8) & 0x00FF00FF) | ((x & 0x00FF00FF) << 8)
        return (x >> 16) | (x << 16)

    @triton.jit
    def _lk_permute(x, seed):
        # Laine-Karras with even multipliers (sampling._LK_MULTIPLIERS).
        x = x + seed
        x = x ^ (x * 0x6C50B47C)
        x = x ^ (x * 0xB82F1E52)
        x = x ^ (x * 0xC7AFE638)
        return x ^ (x * 0x8D22F6E6)

    @triton.jit
    def _unit(bits, F64: tl.constexpr):
        # 24 high bits: exact in float32 and float64, strictly below 1.
        if F64:
            return (bits >> 8).to(tl.float64) * (1.0 / 16777216.0)
        return (bits >> 8).to(tl.float32) * (1.0 / 16777216.0)

    @triton.jit(do_not_specialize=["n", "dims"])
    def uniform_kernel(key_ptr, salt_ptr, dim_salt_ptr, out_ptr, n, dims,
                       F64: tl.constexpr, BLOCK: tl.constexpr, DIMS_STEP: tl.constexpr):
        """out[i, d] = unit(h32(h32(key[i] ^ salt) ^ dim_salt[d])), rows of one program;
        the dimensions DIMS_STEP at a time, so that one compile serves every count."""
        row = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
        ok = row < n
        key = tl.load(key_ptr + row, mask=ok, other=0).to(tl.uint32, bitcast=True)
        base = _h32(key ^ tl.load(salt_ptr).to(tl.uint32, bitcast=True))
        for d0 in range(0, dims, DIMS_STEP):
            d = d0 + tl.arange(0, DIMS_STEP)
            dim_salt = tl.load(dim_salt_ptr + d, mask=d < dims, other=0).to(tl.uint32, bitcast=True)
            bits = _h32(base[:, None] ^ dim_salt[None, :])
            tl.store(out_ptr + row[:, None] * dims + d[None, :], _unit(bits, F64),
                     mask=ok[:, None] & (d < dims)[None, :])

    @triton.jit(do_not_specialize=["n", "npairs"])
    def pairs_kernel(index_ptr, pixel_ptr, seed_ptr, salt_ptr, sobol_ptr, out_ptr, n, npairs,
                     F64: tl.constexpr, BLOCK: tl.constexpr):
        """out[i, p, 0..1]: scrambled Sobol pair p of sample index[i] in pixel[i]'s stream
        (sampling._stratified_pairs, step by step)."""
        row = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
        ok = row < n
        # Sample indices and pixels count by their low 32 bits, as torch's int32 cast keeps them.
        index = tl.load(index_ptr + row, mask=ok, other=0).to(tl.uint32)
        pixel = tl.load(pixel_ptr + row, mask=ok, other=0).to(tl.uint32)
        seed = _h32(tl.load(seed_ptr).to(tl.uint32, bitcast=True))
        key = _h32(seed ^ (pixel ^ 0x5BD1E995))
        idx = _rev32(index)
        for p in range(npairs):
            h = _h32(key ^ tl.load(salt_ptr + p).to(tl.uint32, bitcast=True))
            shuffled = _rev32(_lk_permute(idx, _h32(h ^ 0x1B873593)))
            x0 = _rev32(_lk_permute(shuffled, _h32(h ^ 0xCC9E2D51)))
            # Sobol dimension 1 of the shuffled index: four byte tables of reversed numbers.
            s = tl.load(sobol_ptr + (shuffled & 255)).to(tl.uint32, bitcast=True)
            s = s ^ tl.load(sobol_ptr + 256 + ((shuffled >> 8) & 255)).to(tl.uint32, bitcast=True)
            s = s ^ tl.load(sobol_ptr + 512 + ((shuffled >> 16) & 255)).to(tl.uint32, bitcast=True)
            s = s ^ tl.load(sobol_ptr + 768 + (shuffled >> 24)).to(tl.uint32, bitcast=True)
            x1 = _rev32(_lk_permute(s, _h32(h ^ 0xE6546B64)))
            at = (row * npairs + p) * 2
            tl.store(out_ptr + at, _unit(x0, F64), mask=ok)
            tl.store(out_ptr + at + 1, _unit(x1, F64), mask=ok)


def precompile(device) -> None:
    """Start both kernels' background compiles for ``device``
    (:func:`torchpt.triton_warmup.precompile`, once per process) as a tracer is built;
    the first launches wait for them."""
    _hash_compile(device)
    _pairs_compile(device)


def _hash_compile(device):
    i32, f32 = torch.int32, torch.float32
    return triton_warmup.precompile(("sampler-hash",), device, lambda: uniform_kernel.warmup(
        i32, i32, i32, f32, 1 << 20, 7, F64=False, BLOCK=BLOCK, DIMS_STEP=8, grid=(1,)))


def _pairs_compile(device):
    i32, i64, f32 = torch.int32, torch.int64, torch.float32
    return triton_warmup.precompile(("sampler-pairs",), device, lambda: pairs_kernel.warmup(
        i64, i64, i32, i32, i32, f32, 1 << 20, 3, F64=False, BLOCK=BLOCK, grid=(1,)))


def _takes(dtype: torch.dtype, *tensors: torch.Tensor) -> bool:
    if triton is None or dtype not in _FLOATS:
        return False
    return all(triton_warmup.launches_on(t.device) for t in tensors)


def uniform_from_key(key: torch.Tensor, salt: torch.Tensor, dim_salts: torch.Tensor,
                     dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """:func:`torchpt.sampling.uniform_from_key` in one Triton kernel."""
    if not _takes(dtype, key, salt, dim_salts):
        return sampling.uniform_from_key(key, salt, dim_salts, dtype)
    key = key.to(torch.int32).contiguous()
    dims = dim_salts.to(torch.int32).contiguous()
    n, d = key.shape[0], dims.shape[0]
    out = torch.empty(n, d, dtype=dtype, device=key.device)
    if n:
        triton_warmup.wait(_hash_compile(key.device))
        uniform_kernel[(triton.cdiv(n, BLOCK),)](key, salt.to(torch.int32), dims, out, n, d,
                                                  F64=dtype == torch.float64, BLOCK=BLOCK, DIMS_STEP=8)
    return out


def stratified_pixel_pairs(sample: torch.Tensor, pixel: torch.Tensor, seed_bits: torch.Tensor,
                           salt_bits: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """:func:`torchpt.sampling.stratified_pixel_pairs` in one Triton kernel."""
    if not _takes(dtype, sample, pixel, seed_bits, salt_bits):
        return sampling.stratified_pixel_pairs(sample, pixel, seed_bits, salt_bits, dtype)
    index = sample.to(torch.int64).contiguous()
    pix = pixel.to(torch.int64).contiguous()
    salts = salt_bits.to(torch.int32).contiguous()
    table = sampling.sobol_table_on(sample.device)
    n, p = index.shape[0], salts.shape[0]
    out = torch.empty(n, p, 2, dtype=dtype, device=sample.device)
    if n and p:
        triton_warmup.wait(_pairs_compile(index.device))
        pairs_kernel[(triton.cdiv(n, BLOCK),)](index, pix, seed_bits.to(torch.int32), salts, table, out, n, p,
                                                F64=dtype == torch.float64, BLOCK=BLOCK)
    return out


FUNCTIONS = sampling.SampleFunctions(hash=uniform_from_key, pairs=stratified_pixel_pairs)
