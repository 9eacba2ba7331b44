"""Products of 3-vectors over a batch, written as elementwise multiply-adds.

``(a * b).sum(-1)`` over a last dimension of 3 is a reduction: on the CPU it costs
about three times two ``addcmul``s of the columns (262k rows: 1.9 against 0.56 ms),
and compiled with dynamic shapes it is a reduction over a symbolic length, which
inductor's GPU code runs far slower than the written-out products. Every function
here is elementwise over the columns, so it fuses under ``torch.compile`` and stays
differentiable on any device. ``addcmul`` rounds each multiply-add once, as the CPU's
``torch.linalg.cross`` does.

:func:`sqrt_clamped` is the root those products' users take of a clamped difference
(a cosine from a squared sine), with a derivative that stays finite where it is 0.
"""

from __future__ import annotations

import torch


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a · b (...) of vectors (..., 3), broadcast."""
    return torch.addcmul(torch.addcmul(a[..., 0] * b[..., 0], a[..., 1], b[..., 1]), a[..., 2], b[..., 2])


def matvec(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """m v (..., 3) for matrices m (..., 3, 3) and vectors v (..., 3), broadcast: the
    columns of m weighted by v's components."""
    return torch.addcmul(torch.addcmul(m[..., 0] * v[..., 0:1], m[..., 1], v[..., 1:2]), m[..., 2], v[..., 2:3])


def matvec_transposed(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """mᵀ v (..., 3): the rows of m weighted by v's components (back out of a frame
    whose rows are its axes)."""
    return torch.addcmul(torch.addcmul(m[..., 0, :] * v[..., 0:1], m[..., 1, :], v[..., 1:2]),
                         m[..., 2, :], v[..., 2:3])


def sqrt_clamped(x: torch.Tensor) -> torch.Tensor:
    """√max(x, 0), the same values as ``x.clamp_min(0).sqrt()``, with derivative 0 where
    x ≤ 0 rather than √'s infinite one at 0: rows that are masked out afterwards (total
    internal reflection, a grazing or finished row of the fixed-shape loop) pass a zero
    gradient through, and 0 × inf would be NaN."""
    pos = x > 0
    return torch.where(pos, torch.where(pos, x, 1.0).sqrt(), 0.0)
