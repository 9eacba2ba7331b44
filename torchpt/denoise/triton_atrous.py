"""Fused Triton kernel for one À-Trous level (the CUDA fast path).

One program filters a BLOCK_H×BLOCK_W tile: it loads the centre's 9 feature channels
once, then for each of the 25 taps loads the clamped neighbour (replicate border by index
clamping, no padded copy), evaluates the three edge-stopping terms as one ``exp`` and
accumulates numerator and denominator in registers. Per level the only DRAM traffic is
reading colour, normal and position once (neighbours hit L1/L2) and writing colour once.

The torch path in :mod:`torchpt.denoise.functional` is the reference; this kernel must
match it to 1e-4 relative (``scripts/check_denoise_cuda.py``, ``tests/denoise``).
It covers the plain and the non-finite-masked colour weight with 3-channel colour,
normal and position; other configurations (variance guidance, C ≠ 3, autograd) use the
torch path.

``TRITON_INTERPRET=1`` runs the kernel on CPU tensors (used by the CPU tests).
"""

from __future__ import annotations

import os

import torch

try:  # triton is optional: the torch path covers every case
    import triton
    import triton.language as tl

    _HAVE_TRITON = True
except Exception:  # pragma: no cover - depends on the environment
    _HAVE_TRITON = False

__all__ = ["available", "atrous_triton", "atrous_level_triton"]

_DISABLE_ENV = "TORCHPT_DENOISE_NO_TRITON"
#: (BLOCK_H, BLOCK_W, num_warps) of one program; scripts/bench_denoise.py sweeps a few.
BLOCK: tuple[int, int, int] = (16, 32, 4)


def available() -> bool:
    """True when triton imports and ``TORCHPT_DENOISE_NO_TRITON`` is not set to 1."""
    return _HAVE_TRITON and os.environ.get(_DISABLE_ENV, "0") != "1"


if _HAVE_TRITON:

    @triton.jit
    def _atrous_level_kernel(
        c_ptr, n_ptr, x_ptr, m_ptr, o_ptr, coef_ptr,
        H, W, level, step,
        scb, scc, sch, scw,
        snb, snc, snh, snw,
        sxb, sxc, sxh, sxw,
        smb, smh, smw,
        sob, soc, soh, sow,
        HAS_MASK: tl.constexpr, BLOCK_H: tl.constexpr, BLOCK_W: tl.constexpr,
    ):  # fmt: skip
        pid_w = tl.program_id(0)
        pid_h = tl.program_id(1)
        b = tl.program_id(2).to(tl.int64)
        ys = pid_h * BLOCK_H + tl.arange(0, BLOCK_H)[:, None]
        xs = pid_w * BLOCK_W + tl.arange(0, BLOCK_W)[None, :]
        inside = (ys < H) & (xs < W)
        yc = tl.minimum(ys, H - 1)
        xc = tl.minimum(xs, W - 1)

        kc = tl.load(coef_ptr + level * 3 + 0)  # 1/φ_c,i
        kn = tl.load(coef_ptr + level * 3 + 1)  # 1/(s²·φ_n)
        kx = tl.load(coef_ptr + level * 3 + 2)  # 1/φ_x

        cb = c_ptr + b * scb
        nb = n_ptr + b * snb
        xb = x_ptr + b * sxb
        oc = yc * sch + xc * scw
        on = yc * snh + xc * snw
        ox = yc * sxh + xc * sxw
        c0 = tl.load(cb + oc).to(tl.float32)
        c1 = tl.load(cb + scc + oc).to(tl.float32)
        c2 = tl.load(cb + 2 * scc + oc).to(tl.float32)
        n0 = tl.load(nb + on).to(tl.float32)
        n1 = tl.load(nb + snc + on).to(tl.float32)
        n2 = tl.load(nb + 2 * snc + on).to(tl.float32)
        x0 = tl.load(xb + ox).to(tl.float32)
        x1 = tl.load(xb + sxc + ox).to(tl.float32)
        x2 = tl.load(xb + 2 * sxc + ox).to(tl.float32)
        if HAS_MASK:
            mb = m_ptr + b * smb
            mc = tl.load(mb + yc * smh + xc * smw).to(tl.float32)

        acc0 = tl.zeros((BLOCK_H, BLOCK_W), dtype=tl.float32)
        acc1 = tl.zeros((BLOCK_H, BLOCK_W), dtype=tl.float32)
        acc2 = tl.zeros((BLOCK_H, BLOCK_W), dtype=tl.float32)
        den = tl.zeros((BLOCK_H, BLOCK_W), dtype=tl.float32)
        for iy in tl.static_range(5):
            # B3 weights k(d), d = |i−2| ∈ {0,1,2}, written as a polynomial in d² so the
            # value folds to a compile-time constant: 3/8, 1/4, 1/16.
            ky = 0.375 - 0.140625 * ((iy - 2) * (iy - 2)) + 0.015625 * ((iy - 2) * (iy - 2)) * ((iy - 2) * (iy - 2))
            yq = tl.minimum(tl.maximum(yc + (iy - 2) * step, 0), H - 1)
            for ix in tl.static_range(5):
                kxw = 0.375 - 0.140625 * ((ix - 2) * (ix - 2)) + 0.015625 * ((ix - 2) * (ix - 2)) * ((ix - 2) * (ix - 2))
                xq = tl.minimum(tl.maximum(xc + (ix - 2) * step, 0), W - 1)
                qc = yq * sch + xq * scw
                qn = yq * snh + xq * snw
                qx = yq * sxh + xq * sxw
                d0 = tl.load(cb + qc).to(tl.float32)
                d1 = tl.load(cb + scc + qc).to(tl.float32)
                d2 = tl.load(cb + 2 * scc + qc).to(tl.float32)
                e0 = d0 - c0
                e1 = d1 - c1
                e2 = d2 - c2
                ec = e0 * e0 + e1 * e1 + e2 * e2
                f0 = tl.load(nb + qn).to(tl.float32) - n0
                f1 = tl.load(nb + snc + qn).to(tl.float32) - n1
                f2 = tl.load(nb + 2 * snc + qn).to(tl.float32) - n2
                en = f0 * f0 + f1 * f1 + f2 * f2
                g0 = tl.load(xb + qx).to(tl.float32) - x0
                g1 = tl.load(xb + sxc + qx).to(tl.float32) - x1
                g2 = tl.load(xb + 2 * sxc + qx).to(tl.float32) - x2
                ex = g0 * g0 + g1 * g1 + g2 * g2
                if HAS_MASK:
                    # invalid centre: no colour term; invalid neighbour: weight 0
                    wq = tl.exp(-(kc * ec * mc + kn * en + kx * ex)) * (ky * kxw)
                    wq = wq * tl.load(mb + yq * smh + xq * smw).to(tl.float32)
                else:
                    wq = tl.exp(-(kc * ec + kn * en + kx * ex)) * (ky * kxw)
                den += wq
                acc0 += wq * d0
                acc1 += wq * d1
                acc2 += wq * d2
        inv = 1.0 / tl.maximum(den, 1e-30)
        ob = o_ptr + b * sob
        oo = ys * soh + xs * sow
        tl.store(ob + oo, (acc0 * inv).to(o_ptr.dtype.element_ty), mask=inside)
        tl.store(ob + soc + oo, (acc1 * inv).to(o_ptr.dtype.element_ty), mask=inside)
        tl.store(ob + 2 * soc + oo, (acc2 * inv).to(o_ptr.dtype.element_ty), mask=inside)


def _coefficients(pc, pn, px, color_decay: float, levels: int) -> torch.Tensor:
    """(L, 3) float32 table of 1/φ_c,i, 1/(s²φ_n), 1/φ_x; built on the device without a sync."""
    i = torch.arange(levels, device=pc.device, dtype=torch.float32)
    s2 = torch.exp2(2.0 * i)
    decay = torch.full_like(i, float(color_decay)) ** i
    return torch.stack([1.0 / (pc.float() * decay), 1.0 / (pn.float() * s2), 1.0 / px.float()], dim=1).contiguous()


def atrous_level_triton(
    color: torch.Tensor,
    normal: torch.Tensor,
    position: torch.Tensor,
    coef: torch.Tensor,
    level: int,
    mask: torch.Tensor | None = None,
    out: torch.Tensor | None = None,
    block: tuple[int, int, int] | None = None,
) -> torch.Tensor:
    """One level with the fused kernel.

    Args:
        color, normal, position: B×3×H×W (any float dtype, any strides).
        coef: (L, 3) float32 table from :func:`_coefficients`.
        level: i; the step is 2^i.
        mask: optional B×1×H×W validity mask (1 valid, 0 non-finite colour).
        out: optional B×3×H×W float32 output.
    Returns:
        B×3×H×W float32.
    """
    if not _HAVE_TRITON:
        raise RuntimeError("triton is not importable")
    b, nc, h, w = color.shape
    if nc != 3 or normal.shape[1] != 3 or position.shape[1] != 3:
        raise ValueError("the Triton path needs 3-channel colour, normal and position")
    if out is None:
        out = torch.empty((b, 3, h, w), device=color.device, dtype=torch.float32)
    m = mask if mask is not None else color  # dummy pointer when HAS_MASK is False
    bh, bw, nw = block if block is not None else BLOCK
    grid = (triton.cdiv(w, bw), triton.cdiv(h, bh), b)
    _atrous_level_kernel[grid](
        color, normal, position, m, out, coef,
        h, w, level, 2**level,
        *color.stride(), *normal.stride(), *position.stride(),
        m.stride(0), m.stride(-2), m.stride(-1),
        *out.stride(),
        HAS_MASK=mask is not None, BLOCK_H=bh, BLOCK_W=bw,
        num_warps=nw,
    )  # fmt: skip
    return out


def atrous_triton(color, normal, position, pc, pn, px, color_decay, mask, return_levels):
    """All levels with the fused kernel; returns [c_L] or [c_1, …, c_L] (float32)."""
    levels = pc.shape[0]
    coef = _coefficients(pc, pn, px, color_decay, levels)
    results = []
    c = color
    bufs = [None, None]
    for i in range(levels):
        dst = None if return_levels else bufs[i % 2]
        c = atrous_level_triton(c, normal, position, coef, i, mask if i == 0 else None, out=dst)
        bufs[i % 2] = c
        if return_levels:
            results.append(c)
    return results if return_levels else [c]
