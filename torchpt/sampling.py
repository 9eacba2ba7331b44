"""Counter-based random numbers and warping functions.

Random numbers are a hash of (seed, sample, pixel, bounce, dimension), not a stateful
generator: the image does not depend on the batch size, the device, or how samples
are split between processes, and CPU and CUDA draw the same numbers.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import torch

_MASK = 0xFFFFFFFF

# The integer work is done on 32-bit patterns in int32 tensors: a product of int32s keeps
# exactly the low 32 bits (two's-complement wrap-around on CPUs and GPUs alike), so
# unsigned 32-bit arithmetic needs no masks, only logical right shifts (``_shr``). int32
# halves the bytes of int64 and multiplies natively in CPU vector units (AVX2 has no
# 64-bit multiply): the hash runs ~3x faster than in int64. Public helpers take and give
# int64 values in [0, 2^32), the same numbers.


def _s32(c: int) -> int:
    """The int32 bit pattern of the 32-bit constant ``c``."""
    c &= _MASK
    return c - (1 << 32) if c >= (1 << 31) else c


def _i32(x: torch.Tensor) -> torch.Tensor:
    """Integer tensor -> int32 patterns of its low 32 bits."""
    return x if x.dtype == torch.int32 else x.to(torch.int32)


def _u64(x: torch.Tensor) -> torch.Tensor:
    """int32 patterns -> int64 values in [0, 2^32)."""
    return x.to(torch.int64) & _MASK


def _shr(x: torch.Tensor, k: int) -> torch.Tensor:
    """Logical right shift of int32 patterns (``>>`` on int32 copies the sign bit)."""
    return (x >> k) & ((1 << (32 - k)) - 1)


def mul32(x: torch.Tensor, c: int) -> torch.Tensor:
    """x * c mod 2^32 on int32 patterns: one multiply."""
    return x * _s32(c)


def _h32(x: torch.Tensor) -> torch.Tensor:
    # Wellons' lowbias32 on int32 patterns.
    x = x ^ _shr(x, 16)
    x = mul32(x, 0x7FEB352D)
    x = x ^ _shr(x, 15)
    x = mul32(x, 0x846CA68B)
    return x ^ _shr(x, 16)


def _mix(h: torch.Tensor, v: torch.Tensor | int) -> torch.Tensor:
    return _h32(h ^ (_s32(v) if isinstance(v, int) else _i32(v)))


def hash32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer hash (Wellons' lowbias32) of int64 values in [0, 2^32)."""
    return _u64(_h32(_i32(x)))


def _dim_salts(dims: int, device: torch.device) -> torch.Tensor:
    return _on_device(f"dims{dims}", lambda: torch.tensor([_s32(i * 0x85EBCA6B) for i in range(1, dims + 1)],
                                                          dtype=torch.int32), device)


def _unit_float(bits: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    # 24 high bits: exactly representable in float32, strictly below 1.
    return _shr(bits, 8).to(dtype) * (1.0 / 16777216.0)


class SampleFunctions(NamedTuple):
    """The tensor work behind :meth:`SampleStream.uniform`, replaceable as a whole: the
    tracer takes the C kernels on a CPU (:mod:`torchpt.sampling_cpu`) and the Triton
    kernels on CUDA (:mod:`torchpt.sampling_cuda`), so ~30 integer passes per hash and
    ~100 per set of stratified pairs become one pass each."""

    hash: Callable  # (key, salt, dim_salts, dtype) -> (N, D): uniform_from_key
    pairs: Callable  # (sample, pixel, seed_bits, salts, dtype) -> (N, P, 2): stratified_pixel_pairs


class SampleStream:
    """Random numbers for a set of rays, keyed by (seed, sample, pixel).

    ``uniform(bounce, dims)`` returns (N, dims) floats in [0, 1) that depend only on
    the keys, the bounce and the dimension index. ``strata`` maps a bounce to the
    dimension pairs that are stratified over each pixel's samples instead (a scrambled
    Sobol sequence, :func:`stratify`); they need the rays' ``sample`` and ``pixel``.
    ``functions`` computes them (default: eager; the same numbers either way).
    ``key`` (N,) int32: the 32-bit stream key of each ray (a hash of seed, sample, pixel).
    """

    def __init__(self, seed: int, sample: torch.Tensor, pixel: torch.Tensor,
                 strata: dict[int, tuple[tuple[int, int], ...]] | None = None,
                 functions: SampleFunctions | None = None) -> None:
        # The hashed seed (1,) broadcasts over the rows in the first mix.
        self.key = _mix(_mix(_h32(_seed_bits(seed, sample.device)), sample), pixel)
        self.seed, self.sample, self.pixel, self.strata = seed, sample, pixel, strata
        self.functions = functions or EAGER

    @classmethod
    def from_key(cls, key: torch.Tensor, seed: int = 0, sample: torch.Tensor | None = None,
                 pixel: torch.Tensor | None = None,
                 strata: dict[int, tuple[tuple[int, int], ...]] | None = None,
                 functions: SampleFunctions | None = None) -> "SampleStream":
        s = cls.__new__(cls)
        s.key = _i32(key)
        s.seed, s.sample, s.pixel, s.strata = seed, sample, pixel, strata
        s.functions = functions or EAGER
        return s

    def select(self, index: torch.Tensor) -> "SampleStream":
        take = (lambda t: None if t is None else t.index_select(0, index)) if isinstance(index, torch.Tensor) \
            else (lambda t: None if t is None else t[index])
        return SampleStream.from_key(take(self.key), self.seed, take(self.sample), take(self.pixel), self.strata,
                                     self.functions)

    def uniform(self, bounce: int, dims: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(N, dims) in [0, 1)."""
        dev = self.key.device
        salt = _on_device(f"bounce{bounce}", lambda: torch.tensor([_s32(bounce * 0x9E3779B9 + 0x632BE5AB)],
                                                                  dtype=torch.int32), dev)
        u = self.functions.hash(self.key, salt, _dim_salts(dims, dev), dtype)
        if self.strata and bounce in self.strata:
            u = stratify(u, self.seed, self.sample, self.pixel, bounce, self.strata[bounce], self.functions.pairs)
        return u


def uniform_from_key(key: torch.Tensor, salt: torch.Tensor, dim_salts: torch.Tensor,
                     dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(N, D) floats in [0, 1) from stream keys (N,) int32, a bounce's salt (1,) int32 and
    the dimensions' salts (D,) int32: the hash behind :meth:`SampleStream.uniform`."""
    base = _h32(key ^ salt)
    return _unit_float(_h32(base[:, None] ^ dim_salts), dtype)


def pixel_key(seed: int, pixel: torch.Tensor) -> torch.Tensor:
    """The stream key (N,) int32 of a pixel alone, for samplers that stratify across its samples."""
    return _pixel_key(_seed_bits(seed, pixel.device), pixel)


def _seed_bits(seed: int, device: torch.device) -> torch.Tensor:
    """The seed's int32 pattern (1,), on ``device``."""
    return _on_device(f"seed{_s32(int(seed))}", lambda: torch.tensor([_s32(int(seed))], dtype=torch.int32), device)


def _pixel_key(seed_bits: torch.Tensor, pixel: torch.Tensor) -> torch.Tensor:
    return _mix(_h32(seed_bits), _i32(pixel) ^ 0x5BD1E995)


def stratify(u: torch.Tensor, seed: int, sample: torch.Tensor, pixel: torch.Tensor, bounce: int,
             pairs: tuple[tuple[int, int], ...], pairs_fn: Callable | None = None) -> torch.Tensor:
    """``u`` (N, dims) with the columns of each pair (a, b) replaced by a stratified pair:
    over a pixel's samples they form a scrambled Sobol sequence (see :func:`stratified_pairs`).
    ``pairs_fn`` replaces :func:`stratified_pixel_pairs` (a compiled twin)."""
    pairs = tuple(p for p in pairs if max(p) < u.shape[1])
    if not pairs:
        return u
    dev = u.device
    salts = [(bounce * 0x68E31DA4 + a * 0xB5297A4D + b * 0x1B56C4E9) & _MASK for a, b in pairs]
    salt_bits = _salt_bits(salts, dev)
    # All pairs in one pass over (N, pairs) tensors: as many tensor ops as for one pair.
    xy = (pairs_fn or stratified_pixel_pairs)(sample, pixel, _seed_bits(seed, dev), salt_bits, u.dtype)
    # One index_copy of the contiguous (N, 2P) pairs into their columns: a stack of u's
    # strided columns would read them column by column, a pass per column.
    where = _on_device(f"pair-cols{pairs}", lambda: torch.tensor([c for p in pairs for c in p]), dev)
    return u.index_copy(1, where, xy.reshape(xy.shape[0], -1))


def stratified_pixel_pairs(sample: torch.Tensor, pixel: torch.Tensor, seed_bits: torch.Tensor,
                           salt_bits: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(N, P, 2): :func:`stratified_pairs` of samples ``sample`` (N,) in pixels ``pixel``
    (N,), the key being :func:`pixel_key` of the seed's int32 pattern ``seed_bits`` (1,);
    ``salt_bits`` (P,) int32 name the pairs. Tensors only, so one compiled graph serves
    every seed, bounce and set of pairs."""
    return _stratified_pairs(sample, _pixel_key(seed_bits, pixel), salt_bits, dtype)


# -- stratified (quasi-Monte Carlo) pairs ---------------------------------------------------------
# An Owen-scrambled Sobol (0,2)-sequence per pixel and dimension pair, with the sample
# index shuffled by a nested uniform scramble (Burley 2020, "Practical Hash-based Owen
# Scrambling"). The shuffle maps aligned blocks of 2^k indices onto aligned blocks, so
# the first 2^k samples of a pixel form a (0,k,2)-net; independent seeds per pair keep
# pairs uncorrelated. The scramble is a Laine-Karras style hash on bit-reversed
# values: with even multipliers, output bit j depends only on input bits <= j.
_LK_MULTIPLIERS = (0x6C50B47C, 0xB82F1E52, 0xC7AFE638, 0x8D22F6E6)

_TABLES_BY_DEVICE: dict[tuple[str, torch.device], torch.Tensor] = {}


def _on_device(name: str, table, device: torch.device) -> torch.Tensor:
    """A constant lookup table, copied to each device once. ``table`` is a tensor, or a
    function that builds it (called only on a miss, so hot paths build nothing)."""
    t = _TABLES_BY_DEVICE.get((name, device))
    if t is None:
        t = table() if callable(table) else table
        t = _TABLES_BY_DEVICE.setdefault((name, device), t.reshape(-1).to(device))
    return t


def _reverse_bits32_arith(x: torch.Tensor) -> torch.Tensor:
    # Swap ever larger bit groups (int64 values in [0, 2^32)): builds the table below.
    x = ((x >> 1) & 0x55555555) | ((x & 0x55555555) << 1)
    x = ((x >> 2) & 0x33333333) | ((x & 0x33333333) << 2)
    x = ((x >> 4) & 0x0F0F0F0F) | ((x & 0x0F0F0F0F) << 4)
    x = ((x >> 8) & 0x00FF00FF) | ((x & 0x00FF00FF) << 8)
    return ((x >> 16) & 0xFFFF) | ((x & 0xFFFF) << 16)


def _lookup_table(t: torch.Tensor) -> torch.Tensor:
    # One entry past the indices ever read: a table of 2^k entries would share a size
    # with batches of 2^k rows, which compile's dynamic shapes then assume equal (duck
    # sizing) and recompile for at the next batch size.
    return torch.cat([t.reshape(-1), t.new_zeros(1)])


_REV16 = _lookup_table((_reverse_bits32_arith(torch.arange(1 << 16, dtype=torch.int64)) >> 16).to(torch.int32))


def _rev32(x: torch.Tensor) -> torch.Tensor:
    # Two lookups in a 16-bit reversal table: 6 tensor ops instead of 20 for swapping bit
    # groups, about 4x faster on the CPU.
    tab = _on_device("rev16", _REV16, x.device)
    lo = tab.index_select(0, (x & 0xFFFF).reshape(-1)).reshape(x.shape)
    return (lo << 16) | tab.index_select(0, _shr(x, 16).reshape(-1)).reshape(x.shape)


def reverse_bits32(x: torch.Tensor) -> torch.Tensor:
    """Bit reversal of 32-bit values held in int64 (N,)."""
    return _u64(_rev32(_i32(x)))


def _lk_permute(x: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    x = x + seed
    for c in _LK_MULTIPLIERS:
        x = x ^ mul32(x, c)
    return x


def _owen32(v: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    return _rev32(_lk_permute(_rev32(v), seed))


def owen_scramble32(v: torch.Tensor, seed: torch.Tensor) -> torch.Tensor:
    """Nested uniform (Owen) scramble of 32-bit fixed-point values v (N,) by seeds (N,), int64."""
    return _u64(_owen32(_i32(v), _i32(seed)))


def _sobol1_tables(reversed_bits: bool = False) -> torch.Tensor:
    # Second Sobol dimension: direction numbers v_0 = 2^31, v_k = v_{k-1} ^ (v_{k-1} >> 1);
    # tables (4, 256) XOR the numbers of each byte's set bits. Bit reversal is linear
    # over XOR, so tables of reversed numbers give the reversed point directly.
    v = [1 << 31]
    for _ in range(31):
        v.append(v[-1] ^ (v[-1] >> 1))
    if reversed_bits:
        v = [int(f"{x:032b}"[::-1], 2) for x in v]
    t = [[0] * 256 for _ in range(4)]
    for b in range(4):
        for j in range(256):
            acc = 0
            for bit in range(8):
                if (j >> bit) & 1:
                    acc ^= v[8 * b + bit]
            t[b][j] = _s32(acc)
    return torch.tensor(t, dtype=torch.int32)


_SOBOL1 = _lookup_table(_sobol1_tables())
_SOBOL1_REV = _lookup_table(_sobol1_tables(reversed_bits=True))


def sobol1_table(reversed_bits: bool = False) -> torch.Tensor:
    """The (4·256 + 1,) int32 CPU tables behind :func:`sobol1`: entry 256·b + j XORs the
    direction numbers of byte b's set bits j (bit-reversed numbers if asked)."""
    return _SOBOL1_REV if reversed_bits else _SOBOL1


def sobol_table_on(device: torch.device) -> torch.Tensor:
    """:func:`sobol1_table` of bit-reversed numbers on ``device``, copied there once."""
    return _on_device("sobol1_rev", _SOBOL1_REV, device)


def sobol1(i: torch.Tensor, reversed_bits: bool = False) -> torch.Tensor:
    """Sobol dimension 1 at indices i (any shape, int32 patterns); bit-reversed if asked."""
    tab = _on_device("sobol1_rev", _SOBOL1_REV, i.device) if reversed_bits else _on_device("sobol1", _SOBOL1, i.device)
    flat = i.reshape(-1)
    x = tab.index_select(0, flat & 255)
    for b in range(1, 4):
        x = x ^ tab.index_select(0, ((flat >> (8 * b)) & 255) + 256 * b)
    return x.reshape(i.shape)


def stratified_pairs(index: torch.Tensor, key: torch.Tensor, salts: list[int],
                     dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(N, P, 2) points in [0, 1)^2: sample ``index`` (N,) of P scrambled Sobol pairs keyed by
    ``key`` (N,) (a pixel's stream, :func:`pixel_key`) and ``salts`` (the pairs' names)."""
    return _stratified_pairs(index, key, _salt_bits(salts, key.device), dtype)


def _salt_bits(salts: list[int], device: torch.device) -> torch.Tensor:
    """The int32 patterns (P,) of the pairs' names ``salts``, on ``device``."""
    return _on_device(f"salts{tuple(salts)}", lambda: torch.tensor([_s32(x) for x in salts], dtype=torch.int32), device)


def _stratified_pairs(index: torch.Tensor, key: torch.Tensor, salt: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    h = _h32(_i32(key)[:, None] ^ salt)  # (N, P), as _mix per salt
    shuffled = _owen32(_i32(index)[:, None].expand_as(h), _mix(h, 0x1B873593))
    # Dimension 0 is the bit-reversed index: owen(rev(i)) = rev(lk(i)), one reversal less.
    x0 = _rev32(_lk_permute(shuffled, _mix(h, 0xCC9E2D51)))
    # owen(v) = rev(lk(rev(v))), and rev(sobol1(i)) comes from the reversed tables.
    x1 = _rev32(_lk_permute(sobol1(shuffled, reversed_bits=True), _mix(h, 0xE6546B64)))
    return _unit_float(torch.stack([x0, x1], -1), dtype)


def stratified_pair(index: torch.Tensor, key: torch.Tensor, salt: int,
                    dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(N, 2) points in [0, 1)^2: :func:`stratified_pairs` of one pair (``salt`` its name)."""
    return stratified_pairs(index, key, [salt], dtype)[:, 0]


def concentric_disk(u: torch.Tensor) -> torch.Tensor:
    """Shirley–Chiu concentric map of u (N, 2) in [0,1)^2 to the unit disk (N, 2)."""
    a = 2.0 * u - 1.0
    x, y = a[:, 0], a[:, 1]
    use_x = x.abs() > y.abs()
    safe_x = torch.where(x == 0, 1.0, x)
    safe_y = torch.where(y == 0, 1.0, y)
    r = torch.where(use_x, x, y)
    phi = torch.where(use_x, (math.pi / 4) * (y / safe_x), (math.pi / 2) - (math.pi / 4) * (x / safe_y))
    zero = (x == 0) & (y == 0)
    r = torch.where(zero, 0.0, r)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi)], dim=-1)


def cosine_hemisphere(u: torch.Tensor) -> torch.Tensor:
    """Cosine-weighted directions (N, 3) about +z; pdf = z / pi."""
    d = concentric_disk(u)
    z = (1.0 - torch.addcmul(d[:, 0] * d[:, 0], d[:, 1], d[:, 1])).clamp_min(0.0).sqrt()
    return torch.cat([d, z[:, None]], dim=-1)


def uniform_sphere(u: torch.Tensor) -> torch.Tensor:
    """Uniform directions (N, 3) on the unit sphere; pdf = 1 / (4 pi)."""
    z = 1.0 - 2.0 * u[:, 0]
    r = (1.0 - z * z).clamp_min(0.0).sqrt()
    phi = 2.0 * math.pi * u[:, 1]
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


def orthonormal_frame(n: torch.Tensor) -> torch.Tensor:
    """The frame (N, 3, 3) of unit normals ``n`` (N, 3): rows tangent s, bitangent t and
    n, right-handed. ``frame @ v`` takes world vectors into it, ``frame.T @ v`` back.

    Duff et al. 2017, "Building an Orthonormal Basis, Revisited": branchless, no
    normalisation, robust at n = -z.
    """
    x, y, z = n.unbind(-1)
    sign = torch.where(z >= 0, 1.0, -1.0).to(z.dtype)
    a = -1.0 / (sign + z)
    b = x * y * a
    return torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x,
                        b, sign + y * y * a, -y, x, y, z], dim=-1).unflatten(-1, (3, 3))


def orthonormal_basis(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Tangent s and bitangent t (each (N, 3)) of :func:`orthonormal_frame`."""
    f = orthonormal_frame(n)
    return f[:, 0], f[:, 1]


#: Eager sampling functions (module level, after the functions they name).
EAGER = SampleFunctions(hash=uniform_from_key, pairs=stratified_pixel_pairs)
