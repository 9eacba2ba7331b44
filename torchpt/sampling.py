"""Counter-based random numbers and warping functions.

Random numbers are a hash of (seed, sample, pixel, bounce, dimension), not a stateful
generator: the image does not depend on the batch size, the device, or how samples
are split between processes, and CPU and CUDA draw the same numbers.
"""

from __future__ import annotations

import math

import torch

_MASK = 0xFFFFFFFF


def _mul32(x: torch.Tensor, c: int) -> torch.Tensor:
    # x * c mod 2^32 for x in [0, 2^32), in int64 without overflow: a constant above
    # 2^31 is replaced by c - 2^32 (the same residue), so |x * c| < 2^63, and the mask
    # takes the low 32 bits of the two's-complement product. One multiply, one and.
    return (x * (c - (1 << 32) if c >= (1 << 31) else c)) & _MASK


def hash32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer hash (Wellons' lowbias32) of int64 values in [0, 2^32)."""
    x = x ^ (x >> 16)
    x = _mul32(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = _mul32(x, 0x846CA68B)
    return x ^ (x >> 16)


def mix(h: torch.Tensor, v: torch.Tensor | int) -> torch.Tensor:
    return hash32((h ^ (v & _MASK if isinstance(v, int) else v & _MASK)) & _MASK)


class SampleStream:
    """Random numbers for a set of rays, keyed by (seed, sample, pixel).

    ``uniform(bounce, dims)`` returns (N, dims) floats in [0, 1) that depend only on
    the keys, the bounce and the dimension index.
    """

    def __init__(self, seed: int, sample: torch.Tensor, pixel: torch.Tensor) -> None:
        h = hash32(torch.full_like(sample, int(seed) & _MASK))
        self.key = mix(mix(h, sample), pixel)

    @classmethod
    def from_key(cls, key: torch.Tensor) -> "SampleStream":
        s = cls.__new__(cls)
        s.key = key
        return s

    def select(self, index: torch.Tensor) -> "SampleStream":
        return SampleStream.from_key(self.key.index_select(0, index) if isinstance(index, torch.Tensor) else self.key[index])

    def uniform(self, bounce: int, dims: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        base = mix(self.key, (bounce * 0x9E3779B9 + 0x632BE5AB) & _MASK)
        d = torch.arange(1, dims + 1, device=self.key.device, dtype=torch.int64) * 0x85EBCA6B & _MASK
        bits = hash32((base[:, None] ^ d) & _MASK)
        # 24 high bits: exactly representable in float32, strictly below 1.
        return ((bits >> 8).to(dtype)) * (1.0 / 16777216.0)


def concentric_disk(u: torch.Tensor) -> torch.Tensor:
    """Shirley–Chiu concentric map of u (N, 2) in [0,1)^2 to the unit disk (N, 2)."""
    a = 2.0 * u - 1.0
    x, y = a[:, 0], a[:, 1]
    use_x = x.abs() > y.abs()
    safe_x = torch.where(x == 0, torch.ones_like(x), x)
    safe_y = torch.where(y == 0, torch.ones_like(y), y)
    r = torch.where(use_x, x, y)
    phi = torch.where(use_x, (math.pi / 4) * (y / safe_x), (math.pi / 2) - (math.pi / 4) * (x / safe_y))
    zero = (x == 0) & (y == 0)
    r = torch.where(zero, torch.zeros_like(r), r)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi)], dim=-1)


def cosine_hemisphere(u: torch.Tensor) -> torch.Tensor:
    """Cosine-weighted directions (N, 3) about +z; pdf = z / pi."""
    d = concentric_disk(u)
    z = (1.0 - (d * d).sum(-1)).clamp_min(0.0).sqrt()
    return torch.cat([d, z[:, None]], dim=-1)


def uniform_sphere(u: torch.Tensor) -> torch.Tensor:
    """Uniform directions (N, 3) on the unit sphere; pdf = 1 / (4 pi)."""
    z = 1.0 - 2.0 * u[:, 0]
    r = (1.0 - z * z).clamp_min(0.0).sqrt()
    phi = 2.0 * math.pi * u[:, 1]
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


def orthonormal_basis(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Tangent s and bitangent t (each (N, 3)) with (s, t, n) right-handed.

    Duff et al. 2017, "Building an Orthonormal Basis, Revisited": branchless, no
    normalisation, robust at n = -z.
    """
    x, y, z = n.unbind(-1)
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    s = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], dim=-1)
    t = torch.stack([b, sign + y * y * a, -y], dim=-1)
    return s, t
