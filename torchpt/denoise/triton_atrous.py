"""Fused Triton path of the À-Trous filter (the CUDA fast path).

One call is 1 + L launches and no other device work:

* ``_pack_kernel`` reads colour, normal, position (and albedo) once, in any dtype and
  strides, and writes float32 working buffers: colour c / max(albedo, ε) with the
  validity mask as a fourth channel (NaN/Inf colour → 0, mask 0), and the guide
  [n, x] with NaN/Inf → 0. It also counts the non-finite pixels (for the warning), so the
  filter never waits for the host. Features are scaled here (and colour again by each
  level for the next) so that a tap's exponent is a plain sum of squared differences.
* ``_level_kernel`` filters one BLOCK_H×BLOCK_W tile of one level: it loads the centre's
  features once, then for each of the 24 other taps loads the clamped neighbour (replicate
  border by index clamping, no padded copy), evaluates the three edge-stopping terms as
  one ``exp2`` (log2 e and log2 h folded in, one FFMA per channel) and accumulates in
  registers. The last level writes the caller's B×3×H×W output directly, unscaled,
  remodulated by the albedo and cast to the output dtype.
* ``_level_rows_kernel`` (``Variant.rows`` = 2 or 4) computes the same level with each
  thread owning a stack of pixels 2^i rows apart, whose tap rows overlap: every
  neighbour is loaded once for all the stacked pixels it is a tap of.

:class:`Variant` selects the tile, the warps and the working-buffer layout: ``planar``
(B×4×H×W colour, B×6×H×W guide) or ``interleaved`` (B×H×W×4 colour, B×H×W×8 guide with
n at channels 0–2 and x at 4–6), whose pixels are read with 128-bit vector loads when
``vec`` is set. ``DEFAULT_VARIANT`` is what :func:`torchpt.denoise.atrous` uses;
``scripts/check_denoise_fast_cuda.py`` verifies and times the candidates on a GPU.

The torch path in :mod:`torchpt.denoise.functional` is the reference; every variant must
match it to 1e-4 relative (``tests/denoise/test_triton.py`` through
``TRITON_INTERPRET=1`` on CPU, the two check scripts on CUDA). Variance guidance,
C ≠ 3 and autograd use the torch path.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
from dataclasses import dataclass
from typing import NamedTuple

import torch

try:  # triton is optional: the torch path covers every case
    import triton
    import triton.language as tl

    _HAVE_TRITON = True
except Exception:  # pragma: no cover - depends on the environment
    _HAVE_TRITON = False

__all__ = ["available", "Variant", "DEFAULT_VARIANT", "use_variant", "Coefficients", "coefficients", "atrous_fused"]

_DISABLE_ENV = "TORCHPT_DENOISE_NO_TRITON"
_LAYOUTS = ("planar", "interleaved", "rowplanar")
# Channels of one image row in the row-planar working buffer: colour sets A and B (4 each,
# the two ping-pong partners), then the guide (6).
_RP_SET = 4
_RP_GUIDE = 2 * _RP_SET
_RP_CHANNELS = _RP_GUIDE + 6
_LOG2E = 1.4426950408889634
# Tile of the pack kernel (one pass over the inputs; its shape hardly matters).
_PACK_BLOCK = (8, 64, 4)


@dataclass(frozen=True)
class Variant:
    """One configuration of the fused path (all fields are compile-time choices).

    Attributes:
        block_h, block_w: tile of one program (powers of two).
        num_warps: warps per program.
        layout: working buffers ``"planar"``, ``"interleaved"`` or ``"rowplanar"`` (see
            the module doc; ``"rowplanar"`` only with ``rows`` > 1).
        vec: read a pixel's channels with one 128-bit load (``interleaved`` only).
        dyn_rows: the 5 tap rows as a runtime loop instead of fully unrolled 25 taps
            (less code and fewer live registers; the centre tap is then not skipped).
        stripe: launch order. 0 walks tiles row by row; k > 0 walks vertical stripes k
            tiles wide, so a coarse level's ±2·2^i rows stay in L2 while they are reused.
        stages: with ``dyn_rows``, k > 1 lets triton's pipeliner prefetch the next tap
            rows into shared memory (cp.async, k−1 rows ahead; ~60 KB per stage at 8×32),
            trading occupancy for latency hiding.
        rows: k > 1 (2, 4 or 8) gives each thread k pixels of one column, 2^i rows apart,
            so that at level i they share tap rows: one load of a neighbour serves up to
            k pixels (5·(k+4)/k loads per pixel instead of 25). The tile's BLOCK_H rows
            are then base rows, and the tap columns are a runtime loop.
        sym: with rows > 1, the dx = 0 tap column of the levels without the validity mask
            (every level but the first) is computed from the stacked pixels themselves:
            two stacked pixels 1 or 2 rows of the stack apart are each other's taps with
            the same weight, computed once (13 of the 200 weights at rows = 8), and the
            centre tap (weight 9/64) needs no exp.
    """

    block_h: int = 8
    block_w: int = 32
    num_warps: int = 4
    layout: str = "interleaved"
    vec: bool = True
    dyn_rows: bool = False
    stripe: int = 0
    stages: int = 1
    rows: int = 1
    sym: bool = False

    def __post_init__(self) -> None:
        for name in ("block_h", "block_w", "num_warps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1 and v & (v - 1) == 0):
                raise ValueError(f"Variant.{name} must be a power of two, got {v!r}")
        if self.layout not in _LAYOUTS:
            raise ValueError(f"Variant.layout must be one of {_LAYOUTS}, got {self.layout!r}")
        if self.vec and self.layout != "interleaved":
            raise ValueError("Variant.vec needs layout='interleaved'")
        if not (isinstance(self.stripe, int) and self.stripe >= 0):
            raise ValueError(f"Variant.stripe must be an integer >= 0, got {self.stripe!r}")
        if not (isinstance(self.stages, int) and self.stages >= 1) or (self.stages > 1 and not self.dyn_rows):
            raise ValueError(f"Variant.stages must be 1, or > 1 with dyn_rows, got {self.stages!r}")
        if self.rows not in (1, 2, 4, 8):
            raise ValueError(f"Variant.rows must be 1, 2, 4 or 8, got {self.rows!r}")
        if self.rows > 1 and (self.dyn_rows or self.stripe or self.stages > 1):
            raise ValueError("Variant.rows > 1 has its own tap loop and order: no dyn_rows, stripe or stages")
        if self.sym and self.rows == 1:
            raise ValueError("Variant.sym needs rows > 1 (the stacked-rows kernel)")
        if self.layout == "rowplanar" and self.rows == 1:
            raise ValueError("Variant.layout='rowplanar' needs rows > 1 (the stacked-rows kernel)")

    @property
    def name(self) -> str:
        """Short name, e.g. ``il-vec-8x32w4``; :meth:`parse` reads it back."""
        s = {"interleaved": "il", "planar": "pl", "rowplanar": "rp"}[self.layout] + ("-vec" if self.vec else "")
        s += f"-{self.block_h}x{self.block_w}w{self.num_warps}"
        if self.dyn_rows:
            s += "-dyn"
        if self.stripe:
            s += f"-s{self.stripe}"
        if self.stages > 1:
            s += f"-p{self.stages}"
        if self.rows > 1:
            s += f"-r{self.rows}"
        if self.sym:
            s += "-sym"
        return s

    @classmethod
    def parse(cls, name: str) -> "Variant":
        """Inverse of :attr:`name`."""
        parts = name.strip().split("-")
        try:
            layout = {"il": "interleaved", "pl": "planar", "rp": "rowplanar"}[parts[0]]
            rest = parts[1:]
            vec = bool(rest) and rest[0] == "vec"
            rest = rest[1:] if vec else rest
            hw, nw = rest[0].split("w")
            bh, bw = hw.split("x")
            kw = dict(block_h=int(bh), block_w=int(bw), num_warps=int(nw), layout=layout, vec=vec)
            for p in rest[1:]:
                if p == "dyn":
                    kw["dyn_rows"] = True
                elif p == "sym":
                    kw["sym"] = True
                elif p.startswith("s"):
                    kw["stripe"] = int(p[1:])
                elif p.startswith("p"):
                    kw["stages"] = int(p[1:])
                elif p.startswith("r"):
                    kw["rows"] = int(p[1:])
                else:
                    raise ValueError(p)
        except (KeyError, IndexError, ValueError) as e:
            raise ValueError(f"not a variant name: {name!r} (e.g. 'il-vec-8x32w4', 'pl-16x32w4-dyn-s8-p2')") from e
        return cls(**kw)


#: The variant :func:`torchpt.denoise.atrous` runs (``backend='auto'`` on CUDA or
#: ``'triton'``); ``scripts/check_denoise_fast_cuda.py`` prints the best one for the GPU
#: it runs on. On an H100 (2026-12-22, two runs) this one had the fastest kernels of the
#: five candidates and passed the edge suite: 0.571 and 0.582 ms per call for 5 levels at
#: 1080p (0.509 and 0.512 ms in kernels) against 0.704 ms for the previous default
#: (``pl-1x128w4-r8``) in the first run. Row-planar workspace (one buffer, colour and
#: guide channels of a row side by side), one tile row of 128 columns, eight pixels per
#: thread stacked 2^i rows apart so that they share tap rows, the symmetric dx = 0
#: column computed once; 167 registers, no spills.
DEFAULT_VARIANT = Variant.parse("rp-1x128w4-r8-sym")


@contextlib.contextmanager
def use_variant(variant: Variant | str):
    """Run the block with ``DEFAULT_VARIANT`` set to ``variant`` (a :class:`Variant` or its
    name), restoring it afterwards: ``with use_variant("pl-8x32w4"): atrous(...)``."""
    global DEFAULT_VARIANT
    old = DEFAULT_VARIANT
    DEFAULT_VARIANT = Variant.parse(variant) if isinstance(variant, str) else variant
    try:
        yield DEFAULT_VARIANT
    finally:
        DEFAULT_VARIANT = old


def available() -> bool:
    """True when triton imports and ``TORCHPT_DENOISE_NO_TRITON`` is not set to 1."""
    return _HAVE_TRITON and os.environ.get(_DISABLE_ENV, "0") != "1"


if _HAVE_TRITON:

    @triton.jit
    def _tile(pid, H, W, BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr, STRIPE: tl.constexpr):
        """Program id → the tile's pixel rows (BLOCK_H×1) and columns (1×BLOCK_W)."""
        tiles_w = tl.cdiv(W, BLOCK_W)
        if STRIPE > 0:
            # stripes of STRIPE tile columns, walked top to bottom; the last may be narrower
            per = tl.cdiv(H, BLOCK_H) * STRIPE
            s = pid // per
            width = tl.minimum(tiles_w - s * STRIPE, STRIPE)
            r = pid - s * per
            ty = r // width
            tx = s * STRIPE + r % width
        else:
            ty = pid // tiles_w
            tx = pid % tiles_w
        ys = ty * BLOCK_H + tl.arange(0, BLOCK_H)[:, None]
        xs = tx * BLOCK_W + tl.arange(0, BLOCK_W)[None, :]
        return ys, xs

    @triton.jit
    def _finite(v):
        return (v == v) & (tl.abs(v) <= 3.4028234663852886e38)

    @triton.jit
    def _bounded(v, lim):
        """v clamped to ±lim (functional.MAX_VALUE): scaled, it stays finite (see there)."""
        return tl.minimum(tl.maximum(v, -lim), lim)

    @triton.jit
    def _albedo(ptr, off, sac, eps):
        """Demodulation factor max(nan_to_num(albedo, 1), ε) of 3 channels (sac = 0: one)."""
        a0 = tl.load(ptr + off).to(tl.float32)
        a1 = tl.load(ptr + off + sac).to(tl.float32)
        a2 = tl.load(ptr + off + 2 * sac).to(tl.float32)
        a0 = tl.maximum(tl.where(_finite(a0), a0, 1.0), eps)
        a1 = tl.maximum(tl.where(_finite(a1), a1, 1.0), eps)
        a2 = tl.maximum(tl.where(_finite(a2), a2, 1.0), eps)
        return a0, a1, a2

    @triton.jit
    def _load4(ptr, yq, xq, W, sy, sx, sc, VEC: tl.constexpr, PIX: tl.constexpr, CH0: tl.constexpr, N: tl.constexpr):
        """Channels CH0 … CH0+N−1 (N = 3 or 4) at pixels (yq, xq) as float32 tiles.

        VEC: the buffer is interleaved with PIX channels per pixel; one 128-bit load
        brings channels CH0 … CH0+3 and is split into tiles. Otherwise pixels are sy/sx
        and channels sc elements apart. With N = 3 the fourth value returned is a copy
        of the first (not loaded). Offsets are int32 (one 64-bit address per load).
        """
        if VEC:
            off = (yq * W + xq).to(tl.int64) * PIX + CH0
            v = tl.load(ptr + off[:, :, None] + tl.arange(0, 4)[None, None, :])
            v = tl.reshape(v, (v.shape[0], v.shape[1], 2, 2))
            even, odd = tl.split(v)  # channels (0, 2) and (1, 3)
            v0, v2 = tl.split(even)
            v1, v3 = tl.split(odd)
        else:
            off = yq * sy + xq * sx + CH0 * sc
            v0 = tl.load(ptr + off)
            v1 = tl.load(ptr + off + sc)
            v2 = tl.load(ptr + off + 2 * sc)
            if N > 3:
                v3 = tl.load(ptr + off + 3 * sc)
            else:
                v3 = v0
        return v0, v1, v2, v3

    @triton.jit
    def _log2_b3(d):
        """log2 of the B3 weight k(d) for d ∈ {−2 … 2}: log2(3/8), −2, −4 at |d| = 0, 1, 2
        (a quadratic in d², so it folds to a constant when d is one)."""
        u = d * d
        return -1.4150374992788437 - 0.5645364592624306 * u - 0.020426040458725576 * u * u

    @triton.jit
    def _row(
        iy, SKIP_CENTRE: tl.constexpr, cb, gb, yc, xc, H, W, step,
        c0, c1, c2, mc, n0, n1, n2, x0, x1, x2, rn, rx,
        a0, a1, a2, den,
        scy, scx, scc, sgy, sgx, sgc,
        VEC: tl.constexpr, XCH: tl.constexpr, HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr,
    ):  # fmt: skip
        """Accumulate the 5 taps of tap row iy (iy = 0 … 4 ↔ dy = −2 … 2).

        Features are pre-scaled (colour by √(log2 e/φ_c,i), guide by level 0's
        √(log2 e/φ)), so the exponent is log2 h − ‖Δx‖² − rn·‖Δn‖² − ‖Δc‖², one FFMA
        per channel: rn = φ_n,0/(4^i φ_n,i) and, with X_RATIO, rx = φ_x,0/φ_x,i."""
        yq = tl.minimum(tl.maximum(yc + (iy - 2) * step, 0), H - 1)
        ly = _log2_b3(iy - 2)
        for ix in tl.static_range(5):
            if not (SKIP_CENTRE and ix == 2):
                xq = tl.minimum(tl.maximum(xc + (ix - 2) * step, 0), W - 1)
                d0, d1, d2, mq, p0, p1, p2, q0, q1, q2 = _pixel(
                    cb, gb, yq, xq, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK
                )  # fmt: skip
                a0, a1, a2, den = _tap(
                    a0, a1, a2, den, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
                    d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, ly + _log2_b3(ix - 2), rn, rx, HAS_MASK, X_RATIO,
                )  # fmt: skip
        return a0, a1, a2, den

    @triton.jit
    def _pixel(cb, gb, y, x, W, scy, scx, scc, sgy, sgx, sgc, VEC: tl.constexpr, XCH: tl.constexpr, HAS_MASK: tl.constexpr):
        """A pixel's 10 features (colour, mask, normal, position) at in-range (y, x)."""
        c0, c1, c2, m = _load4(cb, y, x, W, scy, scx, scc, VEC, 4, 0, 4 if HAS_MASK else 3)
        n0, n1, n2, _u = _load4(gb, y, x, W, sgy, sgx, sgc, VEC, 8, 0, 3)
        x0, x1, x2, _v = _load4(gb, y, x, W, sgy, sgx, sgc, VEC, 8, XCH, 3)
        return c0, c1, c2, m, n0, n1, n2, x0, x1, x2

    @triton.jit
    def _pixel_rows(
        cb, gb, y, x, W, scy, scx, scc, sgy, sgx, sgc,
        VEC: tl.constexpr, XCH: tl.constexpr, HAS_MASK: tl.constexpr,
        RP_ROW: tl.constexpr, RP_PITCH: tl.constexpr, RP_GOFF: tl.constexpr,
    ):  # fmt: skip
        """_pixel for the stacked-rows kernel. With RP_PITCH > 0 the buffers are row-planar
        (an image row holds every channel's RP_PITCH values in turn, the guide RP_GOFF
        channels after the colour): one 64-bit address then serves all 9–10 loads, whose
        channel offsets are immediates, and a warp's load of one channel is still one
        contiguous run of a row."""
        if RP_PITCH > 0:
            p = cb + (y * RP_ROW + x).to(tl.int64)
            c0 = tl.load(p)
            c1 = tl.load(p + RP_PITCH)
            c2 = tl.load(p + 2 * RP_PITCH)
            if HAS_MASK:
                m = tl.load(p + 3 * RP_PITCH)
            else:
                m = c0
            n0 = tl.load(p + RP_GOFF * RP_PITCH)
            n1 = tl.load(p + (RP_GOFF + 1) * RP_PITCH)
            n2 = tl.load(p + (RP_GOFF + 2) * RP_PITCH)
            x0 = tl.load(p + (RP_GOFF + 3) * RP_PITCH)
            x1 = tl.load(p + (RP_GOFF + 4) * RP_PITCH)
            x2 = tl.load(p + (RP_GOFF + 5) * RP_PITCH)
        else:
            c0, c1, c2, m, n0, n1, n2, x0, x1, x2 = _pixel(cb, gb, y, x, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK)
        return c0, c1, c2, m, n0, n1, n2, x0, x1, x2

    @triton.jit
    def _tap(
        a0, a1, a2, den, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
        d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, log2h, rn, rx,
        HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr,
    ):  # fmt: skip
        """Add one tap (neighbour d, p, q with log2 of its B3 weight) to the sums of the
        centre (c, n, x)."""
        w = _weight(c0, c1, c2, mc, n0, n1, n2, x0, x1, x2, d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, log2h, rn, rx, HAS_MASK, X_RATIO)
        return a0 + w * d0, a1 + w * d1, a2 + w * d2, den + w

    @triton.jit
    def _pair(
        dy: tl.constexpr,
        ka0, ka1, ka2, kd, k0, k1, k2, kn0, kn1, kn2, kx0, kx1, kx2,
        ja0, ja1, ja2, jd, j0, j1, j2, jn0, jn1, jn2, jx0, jx1, jx2, rn, rx,
        X_RATIO: tl.constexpr,
    ):  # fmt: skip
        """Stacked pixels k and j = k + dy of one column are each other's taps (dx = 0, dy
        and −dy): without the validity mask their weight is symmetric, so it is computed
        once and added to both sums."""
        w = _weight(k0, k1, k2, k0, kn0, kn1, kn2, kx0, kx1, kx2, j0, j1, j2, j0, jn0, jn1, jn2, jx0, jx1, jx2,
                    _log2_b3(0) + _log2_b3(dy), rn, rx, False, X_RATIO)  # fmt: skip
        return ka0 + w * j0, ka1 + w * j1, ka2 + w * j2, kd + w, ja0 + w * k0, ja1 + w * k1, ja2 + w * k2, jd + w

    @triton.jit
    def _weight(
        c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
        d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, log2h, rn, rx,
        HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr,
    ):  # fmt: skip
        """Weight h·w of neighbour (d, p, q) for centre (c, n, x): 2 to the power
        log2 h − ‖Δx‖² − rn·‖Δn‖² − ‖Δc‖² (see _row)."""
        e0 = d0 - c0
        e1 = d1 - c1
        e2 = d2 - c2
        f0 = p0 - n0
        f1 = p1 - n1
        f2 = p2 - n2
        g0 = q0 - x0
        g1 = q1 - x1
        g2 = q2 - x2
        if X_RATIO:
            t = log2h - rx * (g0 * g0 + g1 * g1 + g2 * g2)
        else:
            t = log2h - g0 * g0 - g1 * g1 - g2 * g2
        t = t - rn * (f0 * f0 + f1 * f1 + f2 * f2)
        if HAS_MASK:
            # invalid centre: no colour term (a where: the sum may be inf, and 0·inf is NaN);
            # invalid neighbour: weight 0
            w = tl.exp2(t - tl.where(mc > 0, e0 * e0 + e1 * e1 + e2 * e2, 0.0)) * mq
        else:
            w = tl.exp2(t - e0 * e0 - e1 * e1 - e2 * e2)
        return w

    @triton.jit
    def _level_setup(c_ptr, g_ptr, coef_ptr, level, b, H, W, scb, sgb, VEC: tl.constexpr):
        """Image b's working colour and guide, and level i's row of the coefficient table:
        (colour base, guide base, σ_{i+1}/σ_i, 1/σ_i, r_n, r_x)."""
        if VEC:
            cb = c_ptr + b * H * W * 4
            gb = g_ptr + b * H * W * 8
        else:
            cb = c_ptr + b * scb
            gb = g_ptr + b * sgb
        to_next = tl.load(coef_ptr + level * 4 + 0)  # colour scale of level i+1 / of level i
        unscale = tl.load(coef_ptr + level * 4 + 1)  # 1 / colour scale of level i
        rn = tl.load(coef_ptr + level * 4 + 2)
        rx = tl.load(coef_ptr + level * 4 + 3)
        return cb, gb, to_next, unscale, rn, rx

    @triton.jit
    def _epilogue(
        a0, a1, a2, den, ys, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale,
        albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax,
        VEC: tl.constexpr, WORK: tl.constexpr, FINAL: tl.constexpr, HAS_ALBEDO: tl.constexpr,
        BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr,
    ):  # fmt: skip
        """Normalise the sums of pixels (ys, xs) and store those inside the image: WORK →
        the next level's working colour (scaled by to_next), FINAL → the caller's output
        (unscaled, × albedo, its dtype)."""
        inside = (ys < H) & (xs < W)
        yc = tl.minimum(ys, H - 1)
        xc = tl.minimum(xs, W - 1)
        # den ≥ 9/64 for a valid centre; an invalid one with no valid neighbour has
        # num = den = 0 and gives 0.
        inv = 1.0 / tl.maximum(den, 1e-30)
        r0 = a0 * inv
        r1 = a1 * inv
        r2 = a2 * inv
        if WORK:  # scaled for the next level
            r0 = r0 * to_next
            r1 = r1 * to_next
            r2 = r2 * to_next
            if VEC:
                one = tl.full((BLOCK_H, BLOCK_W), 1.0, tl.float32)
                v = tl.join(tl.join(r0, r2), tl.join(r1, one))  # channels 0, 1, 2, 3 (see _load4)
                v = tl.reshape(v, (BLOCK_H, BLOCK_W, 4))
                off = ((yc * W + xc) * 4)[:, :, None] + tl.arange(0, 4)[None, None, :]
                tl.store(w_ptr + b * H * W * 4 + off, v, mask=inside[:, :, None])
            else:
                wb = w_ptr + b * scb
                off = ys * scy + xs * scx
                tl.store(wb + off, r0, mask=inside)
                tl.store(wb + off + scc, r1, mask=inside)
                tl.store(wb + off + 2 * scc, r2, mask=inside)
        if FINAL:
            r0 = a0 * inv * unscale
            r1 = a1 * inv * unscale
            r2 = a2 * inv * unscale
            if HAS_ALBEDO:
                f0, f1, f2 = _albedo(a_ptr + b * sab, yc * say + xc * sax, sac, albedo_eps)
                r0 = r0 * f0
                r1 = r1 * f1
                r2 = r2 * f2
            ob = o_ptr + b * sob
            off = ys * soy + xs * sox
            dt = o_ptr.dtype.element_ty
            tl.store(ob + off, r0.to(dt), mask=inside)
            tl.store(ob + off + soc, r1.to(dt), mask=inside)
            tl.store(ob + off + 2 * soc, r2.to(dt), mask=inside)

    @triton.jit(do_not_specialize=["level", "step"])
    def _level_kernel(
        c_ptr, g_ptr, w_ptr, o_ptr, a_ptr, coef_ptr,
        H, W, level, step, albedo_eps,
        scb, scc, scy, scx,
        sgb, sgc, sgy, sgx,
        sob, soc, soy, sox,
        sab, sac, say, sax,
        VEC: tl.constexpr, XCH: tl.constexpr, HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr,
        WORK: tl.constexpr, FINAL: tl.constexpr, HAS_ALBEDO: tl.constexpr,
        DYN_ROWS: tl.constexpr, STRIPE: tl.constexpr, STAGES: tl.constexpr,
        BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr,
    ):  # fmt: skip
        """One level. Reads the working colour c (4 channels, the 4th the level-0 mask)
        and guide g; WORK writes c_{i+1} to w (same layout as c, scaled for level i+1),
        FINAL writes the caller's output o (unscaled, × albedo, in o's dtype). Strides
        are in elements; with VEC the working buffers are contiguous interleaved and their
        strides are implied. coef: the (L+1)×4 table of :func:`coefficients`."""
        ys, xs = _tile(tl.program_id(0), H, W, BLOCK_H, BLOCK_W, STRIPE)
        b = tl.program_id(1).to(tl.int64)
        yc = tl.minimum(ys, H - 1)
        xc = tl.minimum(xs, W - 1)
        cb, gb, to_next, unscale, rn, rx = _level_setup(c_ptr, g_ptr, coef_ptr, level, b, H, W, scb, sgb, VEC)
        c0, c1, c2, mc, n0, n1, n2, x0, x1, x2 = _pixel(cb, gb, yc, xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK)

        if DYN_ROWS:
            den = tl.zeros((BLOCK_H, BLOCK_W), dtype=tl.float32)
            a0 = den
            a1 = den
            a2 = den
            for iy in tl.range(0, 5, num_stages=STAGES):
                a0, a1, a2, den = _row(
                    iy, False, cb, gb, yc, xc, H, W, step, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
                    rn, rx, a0, a1, a2, den, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, X_RATIO,
                )  # fmt: skip
        else:
            # the centre tap: h = 9/64, exponent 0 (× its own validity)
            den = tl.full((BLOCK_H, BLOCK_W), 0.140625, tl.float32)
            if HAS_MASK:
                den = den * mc
            a0 = den * c0
            a1 = den * c1
            a2 = den * c2
            for iy in tl.static_range(5):
                a0, a1, a2, den = _row(
                    iy, iy == 2, cb, gb, yc, xc, H, W, step, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
                    rn, rx, a0, a1, a2, den, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, X_RATIO,
                )  # fmt: skip

        _epilogue(
            a0, a1, a2, den, ys, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale,
            albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax,
            VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W,
        )  # fmt: skip

    @triton.jit
    def _stack_tap(
        m: tl.constexpr, k: tl.constexpr, ROWS: tl.constexpr, lx,
        a0, a1, a2, den, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
        d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, rn, rx,
        HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr,
    ):  # fmt: skip
        """Stacked pixel k's use of loaded row m (row m is k's tap row m − k, if in 0 … 4)."""
        if k < ROWS and m - k >= 0 and m - k <= 4:
            a0, a1, a2, den = _tap(
                a0, a1, a2, den, c0, c1, c2, mc, n0, n1, n2, x0, x1, x2,
                d0, d1, d2, mq, p0, p1, p2, q0, q1, q2, lx + _log2_b3(m - k - 2), rn, rx, HAS_MASK, X_RATIO,
            )  # fmt: skip
        return a0, a1, a2, den

    @triton.jit
    def _row_taps(
        m: tl.constexpr, ROWS: tl.constexpr, lx, cb, gb, yq, xq, W, scy, scx, scc, sgy, sgx, sgc,
        a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud,
        A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2, B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2, F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2,
        rn, rx, VEC: tl.constexpr, XCH: tl.constexpr, HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr,
        RP_ROW: tl.constexpr, RP_PITCH: tl.constexpr, RP_GOFF: tl.constexpr,
    ):  # fmt: skip
        """Load tap row m of the stack (image row yq, column xq) once and add it to the sums of every
        stacked pixel it is a tap of (A … H, sums a … u)."""
        e0, e1, e2, eq, p0, p1, p2, q0, q1, q2 = _pixel_rows(cb, gb, yq, xq, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip
        a0, a1, a2, ad = _stack_tap(m, 0, ROWS, lx, a0, a1, a2, ad, A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, rn, rx, HAS_MASK, X_RATIO)  # fmt: skip
        b0, b1, b2, bd = _stack_tap(m, 1, ROWS, lx, b0, b1, b2, bd, B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, rn, rx, HAS_MASK, X_RATIO)  # fmt: skip
        c0, c1, c2, cd = _stack_tap(m, 2, ROWS, lx, c0, c1, c2, cd, C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, rn, rx, HAS_MASK, X_RATIO)  # fmt: skip
        d0, d1, d2, dd = _stack_tap(m, 3, ROWS, lx, d0, d1, d2, dd, D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, rn, rx, HAS_MASK, X_RATIO)  # fmt: skip
        r0, r1, r2, rd = _stack_tap(m, 4, ROWS, lx, r0, r1, r2, rd, E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, rn, rx, HAS_MASK, X_RATIO)  # fmt: skip
        s0, s1, s2, sd = _stack_tap(m, 5, ROWS, lx, s0, s1, s2, sd, F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, rn, rx, HAS_MASK, X_RATIO)  # fmt: skip
        t0, t1, t2, td = _stack_tap(m, 6, ROWS, lx, t0, t1, t2, td, G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, rn, rx, HAS_MASK, X_RATIO)  # fmt: skip
        u0, u1, u2, ud = _stack_tap(m, 7, ROWS, lx, u0, u1, u2, ud, H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2, e0, e1, e2, eq, p0, p1, p2, q0, q1, q2, rn, rx, HAS_MASK, X_RATIO)  # fmt: skip
        return a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud

    @triton.jit(do_not_specialize=["level", "step", "n_base"])
    def _level_rows_kernel(
        c_ptr, g_ptr, w_ptr, o_ptr, a_ptr, coef_ptr,
        H, W, level, step, n_base, albedo_eps,
        scb, scc, scy, scx,
        sgb, sgc, sgy, sgx,
        sob, soc, soy, sox,
        sab, sac, say, sax,
        VEC: tl.constexpr, XCH: tl.constexpr, HAS_MASK: tl.constexpr, X_RATIO: tl.constexpr,
        WORK: tl.constexpr, FINAL: tl.constexpr, HAS_ALBEDO: tl.constexpr,
        ROWS: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr,
        RP_ROW: tl.constexpr, RP_PITCH: tl.constexpr, RP_GOFF: tl.constexpr, SYM: tl.constexpr,
    ):  # fmt: skip
        """One level as _level_kernel computes it, each thread owning ROWS (2, 4 or 8) pixels
        of a column at rows y, y + s, … (s = step): their 5 tap rows overlap, so the
        ROWS + 4 distinct rows of each tap column are loaded once and every load serves
        all the pixels it is a tap of (held in registers, not re-read through L1).

        Base rows t = 0 … n_base − 1 map to y(t) = (t // s)·ROWS·s + t % s, so the stacks
        tile the image: super-rows of ROWS·s rows, each with s stacks. A tile is BLOCK_H
        base rows × BLOCK_W columns."""
        ts, xs = _tile(tl.program_id(0), n_base, W, BLOCK_H, BLOCK_W, 0)
        # base rows t ≥ n_base give y(t) ≥ H (y is increasing): their stores are masked
        y0 = (ts // step) * (ROWS * step) + ts % step
        b = tl.program_id(1).to(tl.int64)
        xc = tl.minimum(xs, W - 1)
        cb, gb, to_next, unscale, rn, rx = _level_setup(c_ptr, g_ptr, coef_ptr, level, b, H, W, scb, sgb, VEC)

        # the stacked pixels k = 0 … 7 (those ≥ ROWS are copies of pixel 0, never used)
        y1 = y0 + 1 * step
        y2 = y0 + 2 * step
        y3 = y0 + 3 * step
        y4 = y0 + 4 * step
        y5 = y0 + 5 * step
        y6 = y0 + 6 * step
        y7 = y0 + 7 * step
        A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2 = _pixel_rows(cb, gb, tl.minimum(y0, H - 1), xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip
        B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2 = A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2
        C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2 = A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2
        D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2 = A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2
        E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2 = A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2
        F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2 = A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2
        G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2 = A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2
        H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2 = A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2
        if ROWS > 1:
            B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2 = _pixel_rows(cb, gb, tl.minimum(y1, H - 1), xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip
        if ROWS > 2:
            C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2 = _pixel_rows(cb, gb, tl.minimum(y2, H - 1), xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip
            D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2 = _pixel_rows(cb, gb, tl.minimum(y3, H - 1), xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip
        if ROWS > 4:
            E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2 = _pixel_rows(cb, gb, tl.minimum(y4, H - 1), xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip
            F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2 = _pixel_rows(cb, gb, tl.minimum(y5, H - 1), xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip
            G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2 = _pixel_rows(cb, gb, tl.minimum(y6, H - 1), xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip
            H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2 = _pixel_rows(cb, gb, tl.minimum(y7, H - 1), xc, W, scy, scx, scc, sgy, sgx, sgc, VEC, XCH, HAS_MASK, RP_ROW, RP_PITCH, RP_GOFF)  # fmt: skip

        z = tl.zeros((BLOCK_H, BLOCK_W), dtype=tl.float32)
        a0, a1, a2, ad = z, z, z, z
        b0, b1, b2, bd = z, z, z, z
        c0, c1, c2, cd = z, z, z, z
        d0, d1, d2, dd = z, z, z, z
        r0, r1, r2, rd = z, z, z, z
        s0, s1, s2, sd = z, z, z, z
        t0, t1, t2, td = z, z, z, z
        u0, u1, u2, ud = z, z, z, z
        # SYM: the dx = 0 column is done after the loop, from the stacked pixels themselves
        for jx in tl.range(0, 4 if SYM else 5):
            if SYM:
                ix = jx + jx // 2  # 0, 1, 3, 4
            else:
                ix = jx
            xq = tl.minimum(tl.maximum(xc + (ix - 2) * step, 0), W - 1)
            lx = _log2_b3(ix - 2)
            for m in tl.static_range(ROWS + 4):
                yq = tl.minimum(tl.maximum(y0 + (m - 2) * step, 0), H - 1)
                a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud = _row_taps(
                    m, ROWS, lx, cb, gb, yq, xq, W, scy, scx, scc, sgy, sgx, sgc, a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud,
                    A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2, B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2, F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2,
                    rn, rx, VEC, XCH, HAS_MASK, X_RATIO, RP_ROW, RP_PITCH, RP_GOFF,
                )  # fmt: skip

        if SYM:
            # dx = 0 without the mask (levels ≥ 1): the centre tap (h = 9/64, w = 1), the
            # pairs of stacked pixels 1 or 2 rows of the stack apart (one weight for two
            # taps), and the 4 rows above and below the stack, which are loaded.
            a0, a1, a2, ad = a0 + 0.140625 * A0, a1 + 0.140625 * A1, a2 + 0.140625 * A2, ad + 0.140625
            if ROWS > 1:
                b0, b1, b2, bd = b0 + 0.140625 * B0, b1 + 0.140625 * B1, b2 + 0.140625 * B2, bd + 0.140625
            if ROWS > 2:
                c0, c1, c2, cd = c0 + 0.140625 * C0, c1 + 0.140625 * C1, c2 + 0.140625 * C2, cd + 0.140625
                d0, d1, d2, dd = d0 + 0.140625 * D0, d1 + 0.140625 * D1, d2 + 0.140625 * D2, dd + 0.140625
            if ROWS > 4:
                r0, r1, r2, rd = r0 + 0.140625 * E0, r1 + 0.140625 * E1, r2 + 0.140625 * E2, rd + 0.140625
                s0, s1, s2, sd = s0 + 0.140625 * F0, s1 + 0.140625 * F1, s2 + 0.140625 * F2, sd + 0.140625
                t0, t1, t2, td = t0 + 0.140625 * G0, t1 + 0.140625 * G1, t2 + 0.140625 * G2, td + 0.140625
                u0, u1, u2, ud = u0 + 0.140625 * H0, u1 + 0.140625 * H1, u2 + 0.140625 * H2, ud + 0.140625
            if ROWS > 1:
                a0, a1, a2, ad, b0, b1, b2, bd = _pair(1, a0, a1, a2, ad, A0, A1, A2, An0, An1, An2, Ax0, Ax1, Ax2, b0, b1, b2, bd, B0, B1, B2, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, rn, rx, X_RATIO)  # fmt: skip
            if ROWS > 2:
                a0, a1, a2, ad, c0, c1, c2, cd = _pair(2, a0, a1, a2, ad, A0, A1, A2, An0, An1, An2, Ax0, Ax1, Ax2, c0, c1, c2, cd, C0, C1, C2, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, rn, rx, X_RATIO)  # fmt: skip
                b0, b1, b2, bd, c0, c1, c2, cd = _pair(1, b0, b1, b2, bd, B0, B1, B2, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, c0, c1, c2, cd, C0, C1, C2, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, rn, rx, X_RATIO)  # fmt: skip
                b0, b1, b2, bd, d0, d1, d2, dd = _pair(2, b0, b1, b2, bd, B0, B1, B2, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, d0, d1, d2, dd, D0, D1, D2, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, rn, rx, X_RATIO)  # fmt: skip
                c0, c1, c2, cd, d0, d1, d2, dd = _pair(1, c0, c1, c2, cd, C0, C1, C2, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, d0, d1, d2, dd, D0, D1, D2, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, rn, rx, X_RATIO)  # fmt: skip
            if ROWS > 4:
                c0, c1, c2, cd, r0, r1, r2, rd = _pair(2, c0, c1, c2, cd, C0, C1, C2, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, r0, r1, r2, rd, E0, E1, E2, En0, En1, En2, Ex0, Ex1, Ex2, rn, rx, X_RATIO)  # fmt: skip
                d0, d1, d2, dd, r0, r1, r2, rd = _pair(1, d0, d1, d2, dd, D0, D1, D2, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, r0, r1, r2, rd, E0, E1, E2, En0, En1, En2, Ex0, Ex1, Ex2, rn, rx, X_RATIO)  # fmt: skip
                d0, d1, d2, dd, s0, s1, s2, sd = _pair(2, d0, d1, d2, dd, D0, D1, D2, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, s0, s1, s2, sd, F0, F1, F2, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, rn, rx, X_RATIO)  # fmt: skip
                r0, r1, r2, rd, s0, s1, s2, sd = _pair(1, r0, r1, r2, rd, E0, E1, E2, En0, En1, En2, Ex0, Ex1, Ex2, s0, s1, s2, sd, F0, F1, F2, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, rn, rx, X_RATIO)  # fmt: skip
                r0, r1, r2, rd, t0, t1, t2, td = _pair(2, r0, r1, r2, rd, E0, E1, E2, En0, En1, En2, Ex0, Ex1, Ex2, t0, t1, t2, td, G0, G1, G2, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, rn, rx, X_RATIO)  # fmt: skip
                s0, s1, s2, sd, t0, t1, t2, td = _pair(1, s0, s1, s2, sd, F0, F1, F2, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, t0, t1, t2, td, G0, G1, G2, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, rn, rx, X_RATIO)  # fmt: skip
                s0, s1, s2, sd, u0, u1, u2, ud = _pair(2, s0, s1, s2, sd, F0, F1, F2, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, u0, u1, u2, ud, H0, H1, H2, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2, rn, rx, X_RATIO)  # fmt: skip
                t0, t1, t2, td, u0, u1, u2, ud = _pair(1, t0, t1, t2, td, G0, G1, G2, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, u0, u1, u2, ud, H0, H1, H2, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2, rn, rx, X_RATIO)  # fmt: skip
            lx = _log2_b3(0)
            for m in tl.static_range(ROWS + 4):
                if m < 2 or m >= ROWS + 2:
                    yq = tl.minimum(tl.maximum(y0 + (m - 2) * step, 0), H - 1)
                    a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud = _row_taps(
                        m, ROWS, lx, cb, gb, yq, xc, W, scy, scx, scc, sgy, sgx, sgc, a0, a1, a2, ad, b0, b1, b2, bd, c0, c1, c2, cd, d0, d1, d2, dd, r0, r1, r2, rd, s0, s1, s2, sd, t0, t1, t2, td, u0, u1, u2, ud,
                        A0, A1, A2, Am, An0, An1, An2, Ax0, Ax1, Ax2, B0, B1, B2, Bm, Bn0, Bn1, Bn2, Bx0, Bx1, Bx2, C0, C1, C2, Cm, Cn0, Cn1, Cn2, Cx0, Cx1, Cx2, D0, D1, D2, Dm, Dn0, Dn1, Dn2, Dx0, Dx1, Dx2, E0, E1, E2, Em, En0, En1, En2, Ex0, Ex1, Ex2, F0, F1, F2, Fm, Fn0, Fn1, Fn2, Fx0, Fx1, Fx2, G0, G1, G2, Gm, Gn0, Gn1, Gn2, Gx0, Gx1, Gx2, H0, H1, H2, Hm, Hn0, Hn1, Hn2, Hx0, Hx1, Hx2,
                        rn, rx, VEC, XCH, HAS_MASK, X_RATIO, RP_ROW, RP_PITCH, RP_GOFF,
                    )  # fmt: skip

        # one store per stacked pixel (triton has no lists of tiles to loop over)
        _epilogue(a0, a1, a2, ad, y0, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W)  # fmt: skip
        if ROWS > 1:
            _epilogue(b0, b1, b2, bd, y1, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W)  # fmt: skip
        if ROWS > 2:
            _epilogue(c0, c1, c2, cd, y2, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W)  # fmt: skip
            _epilogue(d0, d1, d2, dd, y3, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W)  # fmt: skip
        if ROWS > 4:
            _epilogue(r0, r1, r2, rd, y4, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W)  # fmt: skip
            _epilogue(s0, s1, s2, sd, y5, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W)  # fmt: skip
            _epilogue(t0, t1, t2, td, y6, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W)  # fmt: skip
            _epilogue(u0, u1, u2, ud, y7, xs, b, H, W, w_ptr, o_ptr, a_ptr, to_next, unscale, albedo_eps, scb, scc, scy, scx, sob, soc, soy, sox, sab, sac, say, sax, VEC, WORK, FINAL, HAS_ALBEDO, BLOCK_H, BLOCK_W)  # fmt: skip

    @triton.jit
    def _pack_kernel(
        c_ptr, n_ptr, x_ptr, a_ptr, cw_ptr, gw_ptr, cnt_ptr, scale_ptr,
        H, W, albedo_eps, max_value,
        scb, scc, scy, scx,
        snb, snc, sny, snx,
        sxb, sxc, sxy, sxx,
        sab, sac, say, sax,
        wcb, wcc, wcy, wcx,
        wgb, wgc, wgy, wgx,
        XCH: tl.constexpr, HAS_ALBEDO: tl.constexpr, COUNT: tl.constexpr,
        BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr,
    ):  # fmt: skip
        """Inputs (any dtype/strides) → float32 working colour [σ_c·c/a, mask] and guide
        [σ_n·n, σ_x·x]; scale_ptr holds σ_c, σ_n, σ_x (level 0's √(log2 e/φ))."""
        ys, xs = _tile(tl.program_id(0), H, W, BLOCK_H, BLOCK_W, 0)
        b = tl.program_id(1).to(tl.int64)
        inside = (ys < H) & (xs < W)
        yc = tl.minimum(ys, H - 1)
        xc = tl.minimum(xs, W - 1)

        cb = c_ptr + b * scb + yc * scy + xc * scx
        c0 = tl.load(cb).to(tl.float32)
        c1 = tl.load(cb + scc).to(tl.float32)
        c2 = tl.load(cb + 2 * scc).to(tl.float32)
        ok = _finite(c0) & _finite(c1) & _finite(c2)
        c0 = tl.where(ok, c0, 0.0)
        c1 = tl.where(ok, c1, 0.0)
        c2 = tl.where(ok, c2, 0.0)
        if HAS_ALBEDO:
            f0, f1, f2 = _albedo(a_ptr + b * sab, yc * say + xc * sax, sac, albedo_eps)
            c0 = c0 / f0
            c1 = c1 / f1
            c2 = c2 / f2
        sc = tl.load(scale_ptr)
        c0 = _bounded(c0, max_value) * sc
        c1 = _bounded(c1, max_value) * sc
        c2 = _bounded(c2, max_value) * sc
        if COUNT:
            bad = (inside & (ok == 0)).to(tl.int32)
            tl.atomic_add(cnt_ptr, tl.sum(tl.sum(bad, axis=1), axis=0))
        wc = cw_ptr + b * wcb + ys * wcy + xs * wcx
        tl.store(wc, c0, mask=inside)
        tl.store(wc + wcc, c1, mask=inside)
        tl.store(wc + 2 * wcc, c2, mask=inside)
        tl.store(wc + 3 * wcc, ok.to(tl.float32), mask=inside)

        wg = gw_ptr + b * wgb + ys * wgy + xs * wgx
        sn = tl.load(scale_ptr + 1)
        sx = tl.load(scale_ptr + 2)
        for k in tl.static_range(3):
            v = tl.load(n_ptr + b * snb + k * snc + yc * sny + xc * snx).to(tl.float32)
            tl.store(wg + k * wgc, _bounded(tl.where(_finite(v), v, 0.0), max_value) * sn, mask=inside)
            v = tl.load(x_ptr + b * sxb + k * sxc + yc * sxy + xc * sxx).to(tl.float32)
            tl.store(wg + (XCH + k) * wgc, _bounded(tl.where(_finite(v), v, 0.0), max_value) * sx, mask=inside)


class Coefficients(NamedTuple):
    """Per-level constants of the fused path (see :func:`coefficients`)."""

    table: torch.Tensor  #: (L+1)×4 float32 on the device
    x_ratio: bool  #: φ_x may differ between levels (the kernel then multiplies by rx)

    @property
    def levels(self) -> int:
        return self.table.shape[0] - 1


def coefficients(phi_color, phi_normal, phi_position, color_decay: float, levels: int, device) -> Coefficients:
    """The fused path's per-level constants.

    With σ_i = √(log2 e / φ_c,i), φ_c,i = φ_c[i]·decay^i, row i < L of the table is
    [σ_{i+1}/σ_i, 1/σ_i, φ_n[0]/(4^i φ_n[i]), φ_x[0]/φ_x[i]] and row L is the pack
    kernel's [σ_0, √(log2 e/φ_n[0]), √(log2 e/φ_x[0]), 0]: features are scaled once so
    that a tap's exponent (base 2) is a plain sum of squared differences.

    Numbers are tabulated on the host (one copy to the device); tensor φ's (shape () or
    (L,), as from :class:`~torchpt.denoise.ATrous`) are combined on the device without a sync.
    Every φ (φ_c,i after the decay) is clamped to [PHI_MIN, PHI_MAX] as on the torch path,
    so no finite positive φ or decay gives an infinite or zero scale.
    """
    from torchpt.denoise.functional import PHI_MAX, PHI_MIN, decay_factors_on

    x_ratio = isinstance(phi_position, torch.Tensor) and phi_position.numel() > 1
    if not any(isinstance(p, torch.Tensor) for p in (phi_color, phi_normal, phi_position)):
        key = (float(phi_color), float(phi_normal), float(phi_position), float(color_decay), levels)
        return Coefficients(_host_table(*key, torch.device(device)), x_ratio)

    def per_level(p):
        # a number becomes a fill kernel, not a host→device copy (none is allowed while
        # atrous_graph captures)
        if isinstance(p, torch.Tensor):
            t = p.to(device=device, dtype=torch.float32).reshape(-1)
        else:
            t = torch.full((1,), float(p), device=device, dtype=torch.float32)
        t = t.expand(levels) if t.numel() == 1 else t[:levels]
        return t.clamp(PHI_MIN, PHI_MAX)

    i = torch.arange(levels, device=device, dtype=torch.float32)
    pc, pn, px = per_level(phi_color), per_level(phi_normal), per_level(phi_position)
    f = decay_factors_on(float(color_decay), levels + 1, device)
    pci = (torch.cat([pc, pc[-1:]]).double() * f).clamp(PHI_MIN, PHI_MAX).float()  # φ_c,0 … φ_c,L
    sig_all = torch.sqrt(_LOG2E / pci)
    sig = sig_all[:levels]
    nxt = sig_all[1:]  # σ_L (from φ_c[L−1]·decay^L): unused, finite
    # The ratios of per-level φ_n, φ_x can reach 1e±40 (beyond float32): kept within
    # 1e±30 so that they are never 0 or inf and ratio·‖Δ‖² is never 0·inf. The weight
    # differs from the torch path's only for features ≥1e15 or ≤1e-14 scaled units apart.
    rn = (pn[0] / (pn * torch.exp2(2.0 * i))).clamp(1e-30, 1e30)
    rows = torch.stack([nxt / sig, 1.0 / sig, rn, (px[0] / px).clamp(1e-30, 1e30)], dim=1)
    last = torch.stack([sig[0], torch.sqrt(_LOG2E / pn[0]), torch.sqrt(_LOG2E / px[0]), torch.zeros_like(sig[0])])
    return Coefficients(torch.cat([rows, last[None]]).contiguous(), x_ratio)


@functools.lru_cache(maxsize=32)
def _host_table(pc: float, pn: float, px: float, decay: float, levels: int, device: torch.device) -> torch.Tensor:
    """The table for numeric φ's, cached per device (saves a host→device copy per call;
    nothing writes to it)."""
    from torchpt.denoise.functional import PHI_MAX, PHI_MIN, decay_factors

    def clamp(v: float) -> float:
        return min(max(v, PHI_MIN), PHI_MAX)

    pc = clamp(pc)
    sig = [math.sqrt(_LOG2E / clamp(pc * f)) for f in decay_factors(decay, levels + 1)]
    rows = [[sig[i + 1] / sig[i], 1.0 / sig[i], 4.0**-i, 1.0] for i in range(levels)]
    rows.append([sig[0], math.sqrt(_LOG2E / clamp(pn)), math.sqrt(_LOG2E / clamp(px)), 0.0])
    return torch.tensor(rows, dtype=torch.float32).to(device)


def _rp_pitch(w: int) -> int:
    """Row-planar channel pitch: the width rounded up to 128 (a new pitch compiles anew)."""
    return -(-w // 128) * 128


def _workspace(b: int, h: int, w: int, layout: str, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(colour B×4×H×W, guide B×6×H×W) as views over planar, interleaved or row-planar
    float32 storage. Row-planar: one B×H×14×pitch buffer, colour set A at channels 0–3,
    its ping-pong partner B (:func:`partner`) at 4–7, the guide at 8–13."""
    if layout == "interleaved":
        c = torch.empty((b, h, w, 4), device=device, dtype=torch.float32).permute(0, 3, 1, 2)
        g = torch.empty((b, h, w, 8), device=device, dtype=torch.float32).permute(0, 3, 1, 2)
        return c, g
    if layout == "rowplanar":
        buf = torch.empty((b, h, _RP_CHANNELS, _rp_pitch(w)), device=device, dtype=torch.float32)
        return buf[:, :, :_RP_SET, :w].permute(0, 2, 1, 3), buf[:, :, _RP_GUIDE:, :w].permute(0, 2, 1, 3)
    return (
        torch.empty((b, 4, h, w), device=device, dtype=torch.float32),
        torch.empty((b, 6, h, w), device=device, dtype=torch.float32),
    )


def _is_rowplanar(t: torch.Tensor) -> bool:
    return t.dim() == 4 and t.stride(2) == _RP_CHANNELS * t.stride(1) and t.stride(3) == 1


def partner(cw: torch.Tensor) -> torch.Tensor:
    """A working colour buffer for the next level: a new one, or in the row-planar layout
    the other colour set of the same rows."""
    if not _is_rowplanar(cw):
        return torch.empty_like(cw)
    # sets A and B start at channels 0 and _RP_SET of batch 0, row 0
    return cw.as_strided(cw.shape, cw.stride(), _RP_SET * cw.stride(1) - cw.storage_offset())


def _tiles(h: int, w: int, bh: int, bw: int) -> int:
    return triton.cdiv(h, bh) * triton.cdiv(w, bw)


def pack(color, normal, position, albedo, coef: Coefficients, albedo_eps: float, layout: str, count: bool):
    """Run ``_pack_kernel``: returns (working colour, guide, non-finite count or None)."""
    from torchpt.denoise.functional import MAX_VALUE

    b, _, h, w = color.shape
    cw, gw = _workspace(b, h, w, layout, color.device)
    cnt = torch.zeros(1, device=color.device, dtype=torch.int32) if count else cw
    a = albedo if albedo is not None else color
    sac = 0 if a.shape[1] == 1 else a.stride(1)
    bh, bw, nw = _PACK_BLOCK
    _pack_kernel[(_tiles(h, w, bh, bw), b)](
        color, normal, position, a, cw, gw, cnt, coef.table[coef.levels],
        h, w, float(albedo_eps), MAX_VALUE,
        *color.stride(), *normal.stride(), *position.stride(),
        a.stride(0), sac, a.stride(2), a.stride(3),
        *cw.stride(), *gw.stride(),
        XCH=4 if layout == "interleaved" else 3, HAS_ALBEDO=albedo is not None, COUNT=count,
        BLOCK_H=bh, BLOCK_W=bw, num_warps=nw,
    )  # fmt: skip
    return cw, gw, (cnt if count else None)


def _stack_base_rows(h: int, step: int, rows: int) -> int:
    """Base rows of ``_level_rows_kernel``: full super-rows of rows·step image rows have
    step stacks each; the last has one per image row it reaches (≤ step)."""
    last = (h - 1) // (rows * step)
    return last * step + min(step, h - last * rows * step)


def run_level(v: Variant, cw, gw, coef: Coefficients, level: int, *, mask: bool, work=None, out=None, albedo=None, albedo_eps=1e-3):
    """One level of variant ``v`` from working colour ``cw`` and guide ``gw`` (from
    :func:`pack`): writes ``work`` (working layout) and/or ``out`` (B×3×H×W, × albedo).
    Returns triton's handle of the compiled kernel (``n_regs``, ``n_spills`` on a GPU)."""
    b, _, h, w = cw.shape
    wt = work if work is not None else cw  # dummy pointer when WORK is off
    o = out if out is not None else cw
    a = albedo if albedo is not None else cw
    sac = 0 if a.shape[1] == 1 else a.stride(1)
    if v.rows > 1:
        step = 2**level
        n_base = _stack_base_rows(h, step, v.rows)
        rp_row = rp_pitch = rp_goff = 0
        if v.layout == "rowplanar":
            if not (_is_rowplanar(cw) and _is_rowplanar(gw) and cw.stride() == wt.stride()):
                raise ValueError("rowplanar variant: cw, gw and work must be views of one row-planar workspace (pack, partner)")
            rp_pitch = cw.stride(1)
            rp_row = cw.stride(2)
            rp_goff = (gw.storage_offset() - cw.storage_offset()) // rp_pitch
        return _level_rows_kernel[(triton.cdiv(n_base, v.block_h) * triton.cdiv(w, v.block_w), b)](
            cw, gw, wt, o, a, coef.table,
            h, w, level, step, n_base, float(albedo_eps),
            *cw.stride(), *gw.stride(), *o.stride(),
            a.stride(0), sac, a.stride(2), a.stride(3),
            VEC=v.vec, XCH=4 if v.layout == "interleaved" else 3, HAS_MASK=mask, X_RATIO=coef.x_ratio,
            WORK=work is not None, FINAL=out is not None, HAS_ALBEDO=albedo is not None,
            ROWS=v.rows, BLOCK_H=v.block_h, BLOCK_W=v.block_w, RP_ROW=rp_row, RP_PITCH=rp_pitch, RP_GOFF=rp_goff,
            SYM=v.sym and not mask, num_warps=v.num_warps,
        )  # fmt: skip
    return _level_kernel[(_tiles(h, w, v.block_h, v.block_w), b)](
        cw, gw, wt, o, a, coef.table,
        h, w, level, 2**level, float(albedo_eps),
        *cw.stride(), *gw.stride(), *o.stride(),
        a.stride(0), sac, a.stride(2), a.stride(3),
        VEC=v.vec, XCH=4 if v.layout == "interleaved" else 3, HAS_MASK=mask, X_RATIO=coef.x_ratio,
        WORK=work is not None, FINAL=out is not None, HAS_ALBEDO=albedo is not None,
        DYN_ROWS=v.dyn_rows, STRIPE=v.stripe, STAGES=v.stages, BLOCK_H=v.block_h, BLOCK_W=v.block_w,
        num_warps=v.num_warps,
    )  # fmt: skip


def atrous_fused(
    color: torch.Tensor,
    normal: torch.Tensor,
    position: torch.Tensor,
    albedo: torch.Tensor | None,
    coef: Coefficients,
    *,
    albedo_eps: float,
    return_levels: bool = False,
    count: bool = True,
    variant: Variant | None = None,
) -> tuple[list[torch.Tensor], torch.Tensor | None]:
    """The whole filter with the fused kernels.

    Args:
        color, normal, position: B×3×H×W, any float dtype and strides.
        albedo: None, B×1×H×W or B×3×H×W (demodulation as in :func:`~torchpt.denoise.atrous`).
        coef: from :func:`coefficients`; L ≥ 1.
        return_levels: return every level's output, not just the last.
        count: also count the non-finite colour pixels (a :class:`NonFiniteCount`; its
            ``tensor`` is an int32 device tensor of shape (1,), ``int()`` reads it).
        variant: defaults to :data:`DEFAULT_VARIANT`.
    Returns:
        ([c_L] or [c_1 … c_L], each B×3×H×W in color's dtype, remodulated), count or None.
    """
    if not _HAVE_TRITON:
        raise RuntimeError("triton is not importable")
    v = variant if variant is not None else DEFAULT_VARIANT
    levels = coef.levels
    b, nc, h, w = color.shape
    if nc != 3 or normal.shape[1] != 3 or position.shape[1] != 3 or levels < 1:
        raise ValueError("the fused path needs 3-channel colour, normal and position and L >= 1")
    cw, gw, cnt = pack(color, normal, position, albedo, coef, albedo_eps, v.layout, count)
    packed = None
    if cnt is not None and cnt.is_cuda and not torch.cuda.is_current_stream_capturing():
        packed = torch.cuda.Event()
        packed.record()
    spare = partner(cw) if levels > 1 else None  # ping-pong partner of cw
    outs = []
    cur = cw
    for i in range(levels):
        last = i == levels - 1
        dst = None
        if not last:
            dst = spare if cur is cw else cw
        out = torch.empty((b, 3, h, w), device=color.device, dtype=color.dtype) if (last or return_levels) else None
        run_level(v, cur, gw, coef, i, mask=i == 0, work=dst, out=out, albedo=albedo, albedo_eps=albedo_eps)
        if out is not None:
            outs.append(out)
        cur = dst
    return outs, (NonFiniteCount(cnt, packed) if cnt is not None else None)


class NonFiniteCount:
    """The pack kernel's count of non-finite colour pixels, read by ``int()``.

    On CUDA the value is copied on a side stream once the pack kernel is done (``packed``),
    so reading it waits for that kernel only, not for the level kernels queued after it:
    a call returns while its levels still run, and back-to-back calls keep the GPU fed."""

    def __init__(self, cnt: torch.Tensor, packed: "torch.cuda.Event | None") -> None:
        self.tensor = cnt  #: int32 device tensor of shape (1,)
        self._packed = packed

    def __int__(self) -> int:
        if self._packed is None:
            return int(self.tensor)
        side = _side_stream(self.tensor.device)
        side.wait_event(self._packed)
        with torch.cuda.stream(side):
            host = torch.empty(1, dtype=self.tensor.dtype, pin_memory=True)
            host.copy_(self.tensor, non_blocking=True)
            done = torch.cuda.Event()
            done.record(side)
        self.tensor.record_stream(side)  # its memory is not reused before the copy ran
        done.synchronize()
        return int(host[0])


_SIDE_STREAMS: dict = {}


def _side_stream(device: torch.device):
    key = device.index if device.index is not None else torch.cuda.current_device()
    if key not in _SIDE_STREAMS:
        _SIDE_STREAMS[key] = torch.cuda.Stream(device=key)
    return _SIDE_STREAMS[key]

