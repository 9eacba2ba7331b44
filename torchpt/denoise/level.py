"""One edge-avoiding À-Trous level, the reference every path of the filter is checked
against (plain torch, differentiable, any device), and the small colour helpers it and
:mod:`.functional` share. The formula is in :mod:`.functional`'s docstring.

A level takes scalar φ's (folded into the pre-scaled features) or per-pixel ones
(``pixel_inv_phi``: each pixel weighs its own taps with its own φ's), which is what the
learned parameter network (:mod:`.learned`) hands it. With ``fast=True``, a float32 call
on the CPU that needs no gradient runs the same sums in C (:mod:`.cpu_level`) where a
compiler is available.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from torchpt.denoise import cpu_level
from torchpt.denoise.params import TAPS
from torchpt.errors import ShapeError

__all__ = ["atrous_level", "luminance", "luminance_variance", "gauss3", "normalised_variance", "REC709"]

REC709 = (0.2126, 0.7152, 0.0722)

def luminance(c: torch.Tensor) -> torch.Tensor:
    if c.shape[1] == 3:
        r, g, b = c.unbind(1)
        return (REC709[0] * r + REC709[1] * g + REC709[2] * b).unsqueeze(1)
    return c.mean(dim=1, keepdim=True)


def luminance_variance(v: torch.Tensor, channels: int) -> torch.Tensor:
    """Per-channel variances → variance of the luminance (channels assumed independent)."""
    if v.shape[1] == 1:
        return v
    if channels == 3:
        r, g, b = v.unbind(1)
        return (REC709[0] ** 2 * r + REC709[1] ** 2 * g + REC709[2] ** 2 * b).unsqueeze(1)
    return v.mean(dim=1, keepdim=True) / channels


def gauss3(v: torch.Tensor) -> torch.Tensor:
    """3×3 binomial blur (SVGF prefilters the variance this way before taking its root)."""
    k = torch.tensor([0.25, 0.5, 0.25], device=v.device, dtype=v.dtype)
    vp = F.pad(v, (1, 1, 1, 1), mode="replicate")
    h, w = v.shape[-2:]
    rows = k[0] * vp[..., :, 0:w] + k[1] * vp[..., :, 1 : w + 1] + k[2] * vp[..., :, 2 : w + 2]
    return k[0] * rows[..., 0:h, :] + k[1] * rows[..., 1 : h + 1, :] + k[2] * rows[..., 2 : h + 2, :]

# ---------------------------------------------------------------------------------------
# one level (the reference)
# ---------------------------------------------------------------------------------------


def atrous_level(
    color: torch.Tensor,
    geometry: torch.Tensor,
    step: int,
    *,
    color_scale: torch.Tensor | None,
    lum_inv_scale: torch.Tensor | None = None,
    variance: torch.Tensor | None = None,
    mask: torch.Tensor | None = None,
    pixel_inv_phi: torch.Tensor | None = None,
    geometry_groups: tuple[int, int] | None = None,
    geometry_scales: tuple[torch.Tensor | float, torch.Tensor | float] | None = None,
    fast: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One edge-avoiding À-Trous level on pre-scaled features: the reference (plain torch,
    differentiable, any device; taps are accumulated from shifted views of one
    replicate-padded tensor). ``fast``: run the C level instead where it applies (float32
    on the CPU, no gradient, a working compiler).

    Args:
        color: B×C×H×W colour c_i (finite; non-finite pixels already zeroed and masked).
        geometry: B×G×H×W geometry features, already scaled so that their squared distance is
            the normal+position exponent at this level, i.e. [n/(s√φ_n), x/√φ_x].
        step: tap spacing s = 2^i.
        color_scale: 0-d tensor 1/√φ_c,i (plain colour weight), or None in variance mode.
        lum_inv_scale: B×1×H×W, 1/(σ_l·√(g₃(Var)) + ε) for the SVGF luminance weight, or None.
        variance: B×1×H×W luminance variance of c_i to propagate, or None.
        mask: B×1×H×W, 1 where c_i is valid, 0 where it was non-finite; None means all valid.
        pixel_inv_phi: per-pixel edge-stopping strengths, B×3×H×W: the factors of the
            colour, first and second geometry groups' squared distances, taken at the
            centre pixel p (so w(p,q) uses p's parameters, as a per-pixel φ means). With
            it, ``geometry`` is unscaled ([n/s, x]) and split into ``geometry_groups``
            (channel counts), and ``color_scale`` must be None (plain colour term) or the
            variance term is used as without it. None: the scalar form above.
        geometry_scales: (k_0, k_1), numbers or 0-d tensors > 0: ``geometry`` is then
            unscaled, split into ``geometry_groups``, and group g's squared distance is
            multiplied by k_g (a caller can then build [n, x] once for every level). The
            C level takes them as they are; the reference scales the features by √k_g
            (scalar form) or the per-pixel factors by k_g.

    Returns:
        (c_{i+1}: B×C×H×W, Σ h·w: B×1×H×W, propagated variance B×1×H×W or None)
    """
    b, nc, h, w = color.shape
    pad = 2 * step
    use_var = lum_inv_scale is not None
    scales = tuple(geometry_scales) if geometry_scales is not None else ()
    if scales and (len(scales) != 2 or geometry_groups is None):
        raise ShapeError("geometry_scales needs two scales and the geometry_groups they apply to")
    grad = torch.is_grad_enabled() and any(
        isinstance(t, torch.Tensor) and t.requires_grad
        for t in (color, geometry, color_scale, lum_inv_scale, variance, pixel_inv_phi, *scales)
    )
    if fast and not grad and _c_level_applies(color, geometry, pixel_inv_phi, lum_inv_scale, variance, mask):
        return _c_level(color, geometry, step, color_scale, lum_inv_scale, variance, mask, pixel_inv_phi,
                        geometry_groups, scales)
    if scales:
        k0, k1 = scales
        if pixel_inv_phi is not None:
            pixel_inv_phi = torch.cat([pixel_inv_phi[:, :1], pixel_inv_phi[:, 1:2] * k0, pixel_inv_phi[:, 2:3] * k1], 1)
        else:
            g0 = geometry_groups[0]
            geometry = torch.cat([geometry[:, :g0] * _sqrt(k0), geometry[:, g0:] * _sqrt(k1)], 1)
    if pixel_inv_phi is not None:
        return _level_per_pixel(color, geometry, step, pixel_inv_phi, geometry_groups, lum_inv_scale, variance,
                                mask)

    # What the colour term of the exponent compares: scaled colour (plain) or luminance (SVGF).
    if use_var:
        cfeat = luminance(color)
    else:
        assert color_scale is not None
        cfeat = color * color_scale
    if mask is None:
        # Plain path: colour and geometry features stacked so one squared distance covers both.
        feats = torch.cat([cfeat, geometry], dim=1) if not use_var else geometry
    else:
        feats = geometry
    fp = F.pad(feats, (pad, pad, pad, pad), mode="replicate")
    cp = F.pad(color, (pad, pad, pad, pad), mode="replicate")
    # Separate colour features are needed when the colour term is not a plain squared
    # distance (SVGF L1 term) or must be switched off for an invalid centre (mask).
    sep = use_var or mask is not None
    cfp = F.pad(cfeat, (pad, pad, pad, pad), mode="replicate") if sep else None
    mp = F.pad(mask, (pad, pad, pad, pad), mode="replicate") if mask is not None else None
    vp = F.pad(variance, (pad, pad, pad, pad), mode="replicate") if variance is not None else None

    def view(t: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
        return _tap_view(t, pad, step, dy, dx, h, w)

    f_c = view(fp, 0, 0)
    cf_c = view(cfp, 0, 0) if cfp is not None else None
    m_c = view(mp, 0, 0) if mp is not None else None
    num = torch.zeros((b, nc, h, w), device=color.device, dtype=color.dtype)
    den = torch.zeros((b, 1, h, w), device=color.device, dtype=color.dtype)
    vnum = torch.zeros((b, 1, h, w), device=color.device, dtype=color.dtype) if vp is not None else None
    for dy, dx, hq in TAPS:
        d = view(fp, dy, dx) - f_c
        e = (d * d).sum(dim=1, keepdim=True)
        if cf_c is not None:
            dc = view(cfp, dy, dx) - cf_c
            ec = dc.abs() * lum_inv_scale if use_var else (dc * dc).sum(dim=1, keepdim=True)
            if m_c is not None:
                # An invalid centre has no colour to compare; valid neighbours are
                # then weighted by geometry alone. (A where, not ec·m: ec may be inf.)
                ec = torch.where(m_c > 0, ec, 0.0)
            e = e + ec
        wq = torch.exp(-e) * hq
        if mp is not None:
            wq = wq * view(mp, dy, dx)  # invalid neighbours get weight 0
        den = den + wq
        num = num + wq * view(cp, dy, dx)
        if vnum is not None:
            assert vp is not None
            vnum = vnum + wq * wq * view(vp, dy, dx)
    # den ≥ 9/64 whenever the centre is valid; only an invalid centre with no valid
    # neighbour reaches 0, and its numerator is 0 too, so the output is 0 there.
    return num / den.clamp_min(1e-30), den, (normalised_variance(vnum, den) if vnum is not None else None)


def _level_per_pixel(color, geometry, step, inv_phi, groups, lum_inv_scale, variance, mask):
    """:func:`atrous_level` with per-pixel φ's (``pixel_inv_phi``): the exponent is
    Σ_g a_g(p)·‖f_g(q) − f_g(p)‖² over the colour group (or the SVGF term) and the two
    geometry groups, with the factors a_g of the centre pixel p."""
    b, nc, h, w = color.shape
    _check_groups(geometry, inv_phi, groups, color)
    pad = 2 * step
    use_var = lum_inv_scale is not None
    g0 = groups[0]

    def padded(t):
        return F.pad(t, (pad, pad, pad, pad), mode="replicate") if t is not None else None

    cfeat = luminance(color) if use_var else color
    # Without a mask or the variance term, colour and geometry are stacked and each
    # channel gets its group's factor, so a tap costs one product-sum as in the scalar form.
    stacked = mask is None and not use_var
    if stacked:
        geometry = torch.cat([color, geometry], 1)
        reps = torch.tensor([nc, groups[0], groups[1]], device=color.device)
        factors = torch.repeat_interleave(inv_phi, reps, dim=1)
    gp, cp, mp, vp = padded(geometry), padded(color), padded(mask), padded(variance)
    cfp = None if stacked else padded(cfeat)

    def view(t: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
        return _tap_view(t, pad, step, dy, dx, h, w)

    g_c, m_c = view(gp, 0, 0), (view(mp, 0, 0) if mp is not None else None)
    cf_c = view(cfp, 0, 0) if cfp is not None else None
    a_c, a_n, a_x = inv_phi[:, 0:1], inv_phi[:, 1:2], inv_phi[:, 2:3]
    num = torch.zeros((b, nc, h, w), device=color.device, dtype=color.dtype)
    den = torch.zeros((b, 1, h, w), device=color.device, dtype=color.dtype)
    vnum = torch.zeros_like(den) if vp is not None else None
    for dy, dx, hq in TAPS:
        dg = view(gp, dy, dx) - g_c
        if stacked:
            wq = torch.exp(-(factors * dg * dg).sum(1, keepdim=True)) * hq
        else:
            dg = dg * dg
            e = a_n * dg[:, :g0].sum(1, keepdim=True) + a_x * dg[:, g0:].sum(1, keepdim=True)
            dc = view(cfp, dy, dx) - cf_c
            ec = dc.abs() * lum_inv_scale if use_var else a_c * (dc * dc).sum(1, keepdim=True)
            if m_c is not None:
                ec = torch.where(m_c > 0, ec, 0.0)
            wq = torch.exp(-(e + ec)) * hq
        if mp is not None:
            wq = wq * view(mp, dy, dx)
        den = den + wq
        num = num + wq * view(cp, dy, dx)
        if vnum is not None:
            vnum = vnum + wq * wq * view(vp, dy, dx)
    return num / den.clamp_min(1e-30), den, (normalised_variance(vnum, den) if vnum is not None else None)


def _tap_view(t: torch.Tensor, pad: int, step: int, dy: int, dx: int, h: int, w: int) -> torch.Tensor:
    """Tap (dy, dx) at ``step`` of ``t``, replicate-padded by ``pad``: an H×W view."""
    y, x = pad + dy * step, pad + dx * step
    return t[:, :, y : y + h, x : x + w]


def _check_groups(geometry, inv_phi, groups, color) -> None:
    b, _, h, w = color.shape
    if groups is None or len(groups) != 2 or sum(groups) != geometry.shape[1]:
        raise ShapeError(f"geometry_groups {groups} must split the {geometry.shape[1]} geometry channels in two")
    if inv_phi.dim() != 4 or inv_phi.shape[1] != 3 or inv_phi.shape[0] != b or inv_phi.shape[2:] != color.shape[2:]:
        raise ShapeError(f"pixel_inv_phi: expected shape ({b}, 3, {h}, {w}), got {tuple(inv_phi.shape)}")


def _c_level_applies(color, geometry, inv_phi, lum_inv_scale, variance, mask) -> bool:
    ts = [t for t in (color, geometry, inv_phi, lum_inv_scale, variance, mask) if t is not None]
    return (all(t.device.type == "cpu" and t.dtype == torch.float32 for t in ts) and color.shape[1] <= 4
            and cpu_level.available())


def _sqrt(k: torch.Tensor | float) -> torch.Tensor | float:
    return torch.sqrt(k) if isinstance(k, torch.Tensor) else math.sqrt(k)


def _c_level(color, geometry, step, color_scale, lum_inv_scale, variance, mask, inv_phi, groups, scales):
    """:func:`atrous_level`'s sums by :func:`.cpu_level.level`: the colour term is the C
    level's separate one (squared distance times φ_c's factor, or the SVGF term), and
    the geometry groups' scales are the C level's own, so no stacked or scaled copy of
    the features is made."""
    ks = tuple(float(v) for v in scales) or None
    if inv_phi is None:
        one = dict(groups=groups if ks else None, scales=ks)
        if lum_inv_scale is not None:
            return cpu_level.level(color, geometry, step, cmode=2, cfeat=luminance(color), cfactor=lum_inv_scale,
                                   mask=mask, variance=variance, **one)
        return cpu_level.level(color, geometry, step, cmode=1, cfeat=color, cscale=float(color_scale) ** 2,
                               mask=mask, **one)
    _check_groups(geometry, inv_phi, groups, color)
    inv_phi = inv_phi.contiguous()
    per = dict(groups=groups, scales=ks, factor=inv_phi, planes=(1, 2), mask=mask)
    if lum_inv_scale is not None:
        return cpu_level.level(color, geometry, step, cmode=2, cfeat=luminance(color), cfactor=lum_inv_scale,
                               variance=variance, **per)
    return cpu_level.level(color, geometry, step, cmode=1, cfeat=color, cfactor=inv_phi[:, 0:1], **per)


def normalised_variance(vnum: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """Σ w²·Var / (Σ w)² from its numerator and Σ w (both B×1×H×W).

    Σ w ≥ 9/64 at a valid centre; only an invalid one (NaN/Inf colour at level 0) can have
    Σ w ≈ 0, where (Σ w)² underflows to 0 and 0/0 would be a NaN variance (hidden from the
    colour by the next level's √ guard, but not from its gradient). Its variance is 0.
    The inner where keeps the unused branch finite, so its gradient is 0, not NaN.
    """
    ok = den > 1e-15
    d = torch.where(ok, den, 1.0)
    return torch.where(ok, vnum / (d * d), 0.0)
