"""Triton helpers the fused kernels share (only defined where Triton imports)."""

from __future__ import annotations

try:
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover
    triton = None

if triton is not None:

    @triton.jit
    def load3(ptr, at, m):
        """The three floats at ``ptr + at`` (a lane's xyz or rgb), 0 where ``m`` is off."""
        return (tl.load(ptr + at, mask=m, other=0.0), tl.load(ptr + at + 1, mask=m, other=0.0),
                tl.load(ptr + at + 2, mask=m, other=0.0))

    @triton.jit
    def store3(ptr, at, m, x, y, z):
        """x, y, z to ``ptr + at`` … ``+ 2`` where ``m`` is on."""
        tl.store(ptr + at, x, mask=m)
        tl.store(ptr + at + 1, y, mask=m)
        tl.store(ptr + at + 2, z, mask=m)
