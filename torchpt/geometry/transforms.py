"""Affine transforms as 4x4 float64 matrices (column vectors).

Scene loaders build object-to-world matrices here; the packed scene stores them in
float32 on the render device.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch


def translation(t: Sequence[float]) -> torch.Tensor:
    m = torch.eye(4, dtype=torch.float64)
    m[:3, 3] = torch.as_tensor(t, dtype=torch.float64)
    return m


def scaling(s: Sequence[float]) -> torch.Tensor:
    return torch.diag(torch.tensor([*map(float, s), 1.0], dtype=torch.float64))


def rotation_x(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = torch.eye(4, dtype=torch.float64)
    m[1, 1], m[1, 2], m[2, 1], m[2, 2] = c, -s, s, c
    return m


def rotation_y(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = torch.eye(4, dtype=torch.float64)
    m[0, 0], m[0, 2], m[2, 0], m[2, 2] = c, s, -s, c
    return m


def rotation_z(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    m = torch.eye(4, dtype=torch.float64)
    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = c, -s, s, c
    return m


def trs(translate: Sequence[float] = (0, 0, 0), rotate_deg: Sequence[float] = (0, 0, 0),
        scale: Sequence[float] = (1, 1, 1)) -> torch.Tensor:
    """Object-to-world matrix ``T · Rx · Ry · Rz · S`` (the ``.txt`` format's order).

    Scale is applied first, then rotation about z, then y, then x, then translation.
    Angles are in degrees. Returns a (4, 4) float64 tensor.
    """
    rx, ry, rz = (float(a) for a in rotate_deg)
    return translation(translate) @ rotation_x(rx) @ rotation_y(ry) @ rotation_z(rz) @ scaling(scale)


def transform_points(m: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply a (4, 4) affine matrix to points (..., 3)."""
    m = m.to(p.dtype)
    return p @ m[:3, :3].T + m[:3, 3]


def transform_normals(m: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Transform normals (..., 3) by the inverse transpose of ``m``; renormalised."""
    inv_t = torch.linalg.inv(m[:3, :3].to(torch.float64)).T.to(n.dtype)
    out = n @ inv_t.T
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-30)


def det3(m: torch.Tensor) -> torch.Tensor:
    """Determinants (...) of 3x3 matrices (..., 3, 3), expanded along the first row:
    elementwise, differentiable, on any device. ``torch.linalg.det`` on CUDA goes through
    an LU factorisation in a solver library, whose first use in a process costs a
    library load and handle set-up (tenths of a second, more from a cold disk) for a
    few 3x3 maps in the tracer's setup."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def face_normals(corners: torch.Tensor) -> torch.Tensor:
    """Unit normals (T, 3) of triangles with corners (T, 3, 3), in their dtype. The edges and
    their cross product are taken in float64: in float32 a triangle 2e19 wide squares past
    float32's range and its normal would be NaN."""
    w = corners.double()
    n = torch.linalg.cross(w[:, 1] - w[:, 0], w[:, 2] - w[:, 0])
    return (n / n.norm(dim=-1, keepdim=True).clamp_min(1e-300)).to(corners.dtype)


def affine_inverse(m: torch.Tensor) -> torch.Tensor:
    """The inverse (..., 3, 4) of affine maps ``[A | b]`` (..., 3, 4), in their dtype: the
    row [0, 0, 0, 1] appended and the 4x4 inverted, so the translation is inverted with A."""
    row = torch.tensor([0, 0, 0, 1], dtype=m.dtype, device=m.device).expand(*m.shape[:-2], 1, 4)
    return torch.linalg.inv(torch.cat([m, row], -2))[..., :3, :]
