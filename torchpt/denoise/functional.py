"""Edge-avoiding À-Trous wavelet denoiser (Dammertz, Sewtz, Hanika, Lensch, HPG 2010).

For levels i = 0 … L−1 with step s = 2^i and the 5×5 B3-spline kernel h = k kᵀ,
k = (1/16, 1/4, 3/8, 1/4, 1/16)::

    c_{i+1}(p) = Σ_q h(q) w(p,q) c_i(p + s·q) / Σ_q h(q) w(p,q)
    w   = w_c · w_n · w_x
    w_c = min(1, exp(−‖c_i(p) − c_i(p+s·q)‖² / φ_c,i)),  φ_c,i = φ_c · color_decay^i
    w_n = min(1, exp(−(‖n(p) − n(p+s·q)‖² / s²) / φ_n))
    w_x = min(1, exp(−‖x(p) − x(p+s·q)‖² / φ_x))

All exponents are ≤ 0, so the three ``min(1, ·)`` are implied; the product of the three
exponentials is evaluated as one ``exp`` of the summed exponent (one exp per tap instead
of three), which is also what the fused CUDA kernel does.

Implementation notes (why, not what):

* Features are pre-scaled per level (n / (s·√φ_n), x / √φ_x, c / √φ_c,i) so a tap's
  exponent is a single squared distance over the stacked feature channels.
* Taps are accumulated from shifted *views* of one replicate-padded tensor per level;
  the 25 shifted images are never materialised together.
* Without autograd the image is processed in bands of rows so every per-tap temporary
  stays in the CPU's L2 cache; on 2 cores this is ~3× faster than whole-image passes.
* Half-precision inputs are filtered in float32 (exp of a large negative exponent
  underflows cleanly to 0 there, never to NaN) and cast back at the end.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F

from torchpt.errors import ConfigError, ShapeError

__all__ = [
    "atrous",
    "atrous_level",
    "levels_for_filter_size",
    "filter_size_for_levels",
    "count_nonfinite",
    "NonFiniteInputWarning",
    "B3_WEIGHTS",
    "TAPS",
    "DEFAULT_PHI_COLOR",
    "DEFAULT_PHI_NORMAL",
    "DEFAULT_PHI_POSITION",
    "DEFAULT_SIGMA_LUMINANCE",
    "MAX_LEVELS",
    "MAX_FILTER_SIZE",
    "PHI_MIN",
    "PHI_MAX",
]

#: 1-D B3-spline weights; the 5×5 kernel is their outer product.
B3_WEIGHTS = (1.0 / 16.0, 1.0 / 4.0, 3.0 / 8.0, 1.0 / 4.0, 1.0 / 16.0)
#: The 25 taps as (dy, dx, h) with h = k[dy+2]·k[dx+2]; the centre tap is (0, 0, 9/64).
TAPS: tuple[tuple[int, int, float], ...] = tuple(
    (dy, dx, B3_WEIGHTS[dy + 2] * B3_WEIGHTS[dx + 2]) for dy in range(-2, 3) for dx in range(-2, 3)
)

# Defaults for torchpt's G-buffer: linear HDR colour around 0..1, unit normals, world
# positions in a ~10-unit Cornell box (a pixel spans ~0.02 units at 512²). See docs/denoiser.md.
DEFAULT_PHI_COLOR = 4.0
DEFAULT_PHI_NORMAL = 0.1
DEFAULT_PHI_POSITION = 0.1
DEFAULT_SIGMA_LUMINANCE = 4.0

#: Most levels a call may ask for. Level L−1 has step 2^(L−1) = 32768 at L = 16 and a
#: footprint of 4(2^16 − 1) + 1 = 262141 px, wider than any image: more levels only add
#: passes whose taps all land on the image border.
MAX_LEVELS = 16
#: Largest ``filter_size`` (the footprint of :data:`MAX_LEVELS` levels).
MAX_FILTER_SIZE = 4 * (2**MAX_LEVELS - 1) + 1
#: Range the filter uses for each φ (φ_c,i after the decay, φ_n, φ_x, σ_l). Any finite
#: positive value is accepted; values beyond the range act as the bound. In float32 the
#: weights are already 0 (below) or 1 (above) there for any realistic feature difference,
#: and the bound keeps the feature scales 1/√φ finite and non-zero, so an extreme φ or
#: color_decay can never turn into inf·0 = NaN.
PHI_MIN = 1e-20
PHI_MAX = 1e20
#: Largest magnitude the filter works with: finite colour (after the albedo
#: demodulation), normal, position and variance values beyond ±MAX_VALUE are clamped to
#: it. A feature is scaled by at most 1/√PHI_MIN = 1e10 (√(log2 e/PHI_MIN) ≈ 1.2e10 on the
#: fused path), so a scaled feature stays below 1.2e38 and finite in float32: the
#: difference of two may overflow to ±inf, but that only makes the weight exp(−inf) = 0,
#: never inf − inf = NaN. (Radiance that large is not a render: the tracer caps emitted
#: radiance at 1e15.)
MAX_VALUE = 1e28

#: Values of ``backend`` (see :func:`atrous`).
BACKENDS = ("auto", "torch", "compile", "triton")

_REC709 = (0.2126, 0.7152, 0.0722)
# Rows per band in the no-grad CPU path are chosen so one band of one channel is about
# this many pixels: per-tap temporaries (≈ 12 channels) then fit in a 2 MiB L2.
_BAND_PIXELS = 24 * 1024


class NonFiniteInputWarning(RuntimeWarning):
    """Emitted when the colour input holds NaN/Inf pixels (they are masked, never spread)."""


class _Result(NamedTuple):
    output: torch.Tensor
    levels: list[torch.Tensor]


def levels_for_filter_size(filter_size: int) -> int:
    """Smallest L with 4(2^L − 1) + 1 ≥ filter_size (the original UI's "filter size")."""
    if isinstance(filter_size, bool) or not isinstance(filter_size, int) or filter_size < 1:
        raise ConfigError(f"filter_size must be an integer >= 1, got {filter_size!r}")
    if filter_size > MAX_FILTER_SIZE:
        raise ConfigError(
            f"filter_size must be at most {MAX_FILTER_SIZE} (the footprint of {MAX_LEVELS} levels), got {filter_size!r}"
        )
    levels = 0
    while filter_size_for_levels(levels) < filter_size:
        levels += 1
    return levels


def filter_size_for_levels(levels: int) -> int:
    """Footprint in pixels of L levels: 4(2^L − 1) + 1."""
    return 4 * (2**levels - 1) + 1


def check_levels(levels: object, name: str = "levels") -> int:
    """``levels`` as an int in [0, MAX_LEVELS]; ConfigError naming ``name`` otherwise."""
    if isinstance(levels, bool) or not isinstance(levels, int) or not 0 <= levels <= MAX_LEVELS:
        raise ConfigError(f"{name} must be an integer from 0 to {MAX_LEVELS}, got {levels!r}")
    return levels


def check_positive(name: str, value: object) -> float:
    """``value`` as a float if it is a finite number > 0 (not a bool); ConfigError naming
    ``name`` and the value otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
    try:
        ok = value > 0 and math.isfinite(value)
    except OverflowError:  # an int too large for a float
        ok = False
    if not ok:
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def decay_factors(color_decay: float, n: int) -> list[float]:
    """color_decay^i for i = 0 … n−1 in float64, limited to [PHI_MIN/PHI_MAX, PHI_MAX/PHI_MIN]
    (beyond that φ_c · decay^i is clamped to the φ range anyway), so that no power
    overflows or underflows to 0 for any finite positive decay."""
    hi = math.log(PHI_MAX / PHI_MIN)
    ld = math.log(color_decay)
    out = []
    for i in range(n):
        e = i * ld
        # in range the plain power (exact for powers of two); beyond it the clamped exp
        out.append(float(color_decay) ** i if abs(e) < hi else math.exp(math.copysign(hi, e)))
    return out


def decayed_phi_color(pc: torch.Tensor, color_decay: float) -> torch.Tensor:
    """φ_c,i = φ_c[i] · color_decay^i for a (L,) tensor ``pc``, clamped to [PHI_MIN, PHI_MAX].

    The product is formed in float64 (the factors span 1e-40 … 1e40) and cast back, so
    gradients to ``pc`` stay finite; in range, and for decays that are powers of two, the
    result equals ``pc * color_decay**i`` exactly.
    """
    f = decay_factors_on(color_decay, pc.shape[0], pc.device)
    return (pc.to(torch.float64) * f).clamp(PHI_MIN, PHI_MAX).to(pc.dtype)


def decay_factors_on(color_decay: float, n: int, device: torch.device) -> torch.Tensor:
    """:func:`decay_factors` as a (n,) float64 tensor made on ``device`` (no host→device
    copy, which on CUDA would wait for the stream). The limits keep every factor finite
    and non-zero, so a clamped φ's gradient is 0, never 0·inf."""
    lim = PHI_MAX / PHI_MIN
    i = torch.arange(n, device=device, dtype=torch.float64)
    return torch.pow(float(color_decay), i).clamp(1.0 / lim, lim)


def count_nonfinite(color: torch.Tensor) -> torch.Tensor:
    """Number of pixels (over B×H×W) whose colour has any NaN/Inf channel; 0-d int64 tensor."""
    return (~torch.isfinite(color).all(dim=1)).sum()


# ---------------------------------------------------------------------------------------
# input checking
# ---------------------------------------------------------------------------------------


def _check_image(name: str, t: object, ref: torch.Tensor | None, channels: Sequence[int] | None) -> None:
    if not isinstance(t, torch.Tensor):
        raise ShapeError(f"{name}: expected a torch.Tensor B×C×H×W, got {type(t).__name__}")
    if t.dim() != 4:
        raise ShapeError(f"{name}: expected 4 dims B×C×H×W, got shape {tuple(t.shape)}")
    if not t.is_floating_point():
        raise ShapeError(f"{name}: expected a floating-point dtype, got {t.dtype}")
    if channels is not None and t.shape[1] not in channels:
        want = " or ".join(str(c) for c in channels)
        raise ShapeError(f"{name}: expected {want} channels (B×C×H×W), got shape {tuple(t.shape)}")
    if ref is not None:
        b, _, h, w = ref.shape
        if t.shape[0] != b or t.shape[2] != h or t.shape[3] != w:
            raise ShapeError(
                f"{name}: expected B×C×H×W with B={b}, H={h}, W={w} (as color), got shape {tuple(t.shape)}"
            )
        if t.device != ref.device:
            raise ShapeError(f"{name}: expected device {ref.device} (as color), got {t.device}")


def _check_phi(name: str, phi: float | torch.Tensor, levels: int) -> None:
    """A φ is a positive finite number, or a tensor of shape (), (1,) or (≥ levels,)."""
    if isinstance(phi, torch.Tensor):
        if phi.numel() != 1 and (phi.dim() != 1 or phi.shape[0] < levels):
            raise ShapeError(f"{name}: expected a scalar or a ({levels},) tensor, got shape {tuple(phi.shape)}")
        # Values are checked where that costs no device sync and no graph break: on the
        # CPU, outside tracing. (On a GPU they are only clamped to the φ range.)
        if phi.device.type == "cpu" and not torch.compiler.is_compiling():
            v = phi.detach()[: max(levels, 1)] if phi.numel() != 1 else phi.detach().reshape(1)
            if not bool((torch.isfinite(v) & (v > 0)).all()):
                raise ConfigError(f"{name} must hold positive finite values, got {v.tolist()}")
        return
    if isinstance(phi, bool) or not isinstance(phi, (int, float)):
        raise ConfigError(f"{name} must be a positive number or tensor, got {phi!r}")
    check_positive(name, phi)


def _per_level(name: str, phi: float | torch.Tensor, levels: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """φ as a (levels,) tensor clamped to [PHI_MIN, PHI_MAX]: a scalar is broadcast, a
    (levels,) tensor is used per level (its values are not checked: that would sync)."""
    _check_phi(name, phi, levels)
    if isinstance(phi, torch.Tensor):
        t = phi.to(device=device, dtype=dtype)
        t = t.reshape(1).expand(levels) if t.numel() == 1 else t[:levels]
        return t.clamp(PHI_MIN, PHI_MAX)
    return torch.full((levels,), min(max(float(phi), PHI_MIN), PHI_MAX), device=device, dtype=dtype)


def _warn_nonfinite(n_bad: int) -> None:
    warnings.warn(
        f"atrous: {n_bad} non-finite colour pixel(s) masked (weight 0 as neighbours, "
        "filled from valid neighbours)",
        NonFiniteInputWarning,
        stacklevel=3,
    )


def _guide(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A guide image in the working dtype: NaN/Inf → 0, finite values clamped to ±MAX_VALUE."""
    return torch.nan_to_num(t.to(dtype), nan=0.0, posinf=0.0, neginf=0.0).clamp(-MAX_VALUE, MAX_VALUE)


def _luminance(c: torch.Tensor) -> torch.Tensor:
    if c.shape[1] == 3:
        r, g, b = c.unbind(1)
        return (_REC709[0] * r + _REC709[1] * g + _REC709[2] * b).unsqueeze(1)
    return c.mean(dim=1, keepdim=True)


def _luminance_variance(v: torch.Tensor, channels: int) -> torch.Tensor:
    """Per-channel variances → variance of the luminance (channels assumed independent)."""
    if v.shape[1] == 1:
        return v
    if channels == 3:
        r, g, b = v.unbind(1)
        return (_REC709[0] ** 2 * r + _REC709[1] ** 2 * g + _REC709[2] ** 2 * b).unsqueeze(1)
    return v.mean(dim=1, keepdim=True) / channels


def _gauss3(v: torch.Tensor) -> torch.Tensor:
    """3×3 binomial blur (SVGF prefilters the variance this way before taking its root)."""
    k = torch.tensor([0.25, 0.5, 0.25], device=v.device, dtype=v.dtype)
    vp = F.pad(v, (1, 1, 1, 1), mode="replicate")
    h, w = v.shape[-2:]
    rows = k[0] * vp[..., :, 0:w] + k[1] * vp[..., :, 1 : w + 1] + k[2] * vp[..., :, 2 : w + 2]
    return k[0] * rows[..., 0:h, :] + k[1] * rows[..., 1 : h + 1, :] + k[2] * rows[..., 2 : h + 2, :]


def _is_tracing() -> bool:
    compiler = getattr(torch, "compiler", None)
    if compiler is None:
        return False
    if getattr(compiler, "is_compiling", lambda: False)():
        return True
    return bool(getattr(compiler, "is_exporting", lambda: False)())


# ---------------------------------------------------------------------------------------
# one level (torch reference / CPU path)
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
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One edge-avoiding À-Trous level on pre-scaled features (torch path).

    Args:
        color: B×C×H×W colour c_i (finite; non-finite pixels already zeroed and masked).
        geometry: B×G×H×W geometry features, already scaled so that their squared distance is
            the normal+position exponent at this level, i.e. [n/(s√φ_n), x/√φ_x].
        step: tap spacing s = 2^i.
        color_scale: 0-d tensor 1/√φ_c,i (plain colour weight), or None in variance mode.
        lum_inv_scale: B×1×H×W, 1/(σ_l·√(g₃(Var)) + ε) for the SVGF luminance weight, or None.
        variance: B×1×H×W luminance variance of c_i to propagate, or None.
        mask: B×1×H×W, 1 where c_i is valid, 0 where it was non-finite; None means all valid.

    Returns:
        (c_{i+1}: B×C×H×W, Σ h·w: B×1×H×W, propagated variance B×1×H×W or None)
    """
    b, nc, h, w = color.shape
    pad = 2 * step
    use_var = lum_inv_scale is not None
    grad = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (color, geometry, color_scale, lum_inv_scale, variance)
    )

    # What the colour term of the exponent compares: scaled colour (plain) or luminance (SVGF).
    if use_var:
        cfeat = _luminance(color)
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

    if _is_tracing() and COMPILE_OPTIONS["form"] == "tap-grid":
        return _level_tap_grid(color, cp, fp, cfp, mp, vp, step, use_var, lum_inv_scale)
    if grad or color.device.type != "cpu":
        rows = h  # one band: autograd wants a simple graph, GPUs want big kernels
    else:
        rows = max(1, min(h, _BAND_PIXELS // max(1, w * b)))

    outs, dens, vars_ = [], [], []
    for r0 in range(0, h, rows):
        r1 = min(h, r0 + rows)
        th = r1 - r0

        def view(t: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
            y = r0 + pad + dy * step
            x = pad + dx * step
            return t[:, :, y : y + th, x : x + w]

        f_c = view(fp, 0, 0)
        cf_c = view(cfp, 0, 0) if cfp is not None else None
        m_c = view(mp, 0, 0) if mp is not None else None
        li_c = lum_inv_scale[:, :, r0:r1, :] if use_var else None

        num = torch.zeros((b, nc, th, w), device=color.device, dtype=color.dtype)
        den = torch.zeros((b, 1, th, w), device=color.device, dtype=color.dtype)
        vnum = torch.zeros((b, 1, th, w), device=color.device, dtype=color.dtype) if vp is not None else None
        for dy, dx, hq in TAPS:
            d = view(fp, dy, dx) - f_c
            e = (d * d).sum(dim=1, keepdim=True)
            if cf_c is not None:
                dc = view(cfp, dy, dx) - cf_c
                ec = dc.abs() * li_c if use_var else (dc * dc).sum(dim=1, keepdim=True)
                if m_c is not None:
                    # An invalid centre has no colour to compare; valid neighbours are
                    # then weighted by geometry alone. (A where, not ec·m: ec may be inf.)
                    ec = torch.where(m_c > 0, ec, 0.0)
                e = e + ec
            wq = torch.exp(-e) * hq
            if mp is not None:
                wq = wq * view(mp, dy, dx)  # invalid neighbours get weight 0
            if grad:
                den = den + wq
                num = num + wq * view(cp, dy, dx)
            else:
                den += wq
                num.addcmul_(wq, view(cp, dy, dx))
            if vnum is not None:
                assert vp is not None
                vq = wq * wq * view(vp, dy, dx)
                vnum = vnum + vq if grad else vnum.add_(vq)
        # den ≥ 9/64 whenever the centre is valid; only an invalid centre with no valid
        # neighbour reaches 0, and its numerator is 0 too, so the output is 0 there.
        safe = den.clamp_min(1e-30)
        outs.append(num / safe)
        dens.append(den)
        if vnum is not None:
            vars_.append(_normalised_variance(vnum, den))
    if len(outs) == 1:
        return outs[0], dens[0], (vars_[0] if vars_ else None)
    return torch.cat(outs, 2), torch.cat(dens, 2), (torch.cat(vars_, 2) if vars_ else None)


def _normalised_variance(vnum: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """Σ w²·Var / (Σ w)² from its numerator and Σ w (both B×1×H×W).

    Σ w ≥ 9/64 at a valid centre; only an invalid one (NaN/Inf colour at level 0) can have
    Σ w ≈ 0, where (Σ w)² underflows to 0 and 0/0 would be a NaN variance (hidden from the
    colour by the next level's √ guard, but not from its gradient). Its variance is 0.
    The inner where keeps the unused branch finite, so its gradient is 0, not NaN.
    """
    ok = den > 1e-15
    d = torch.where(ok, den, 1.0)
    return torch.where(ok, vnum / (d * d), 0.0)


def _tap_grid(t: torch.Tensor, step: int, h: int, w: int) -> torch.Tensor:
    """The 25 taps of a replicate-padded B×C×(h+4s)×(w+4s) tensor as one B×C×5×5×h×w
    strided view (no copy): [..., 2+dy, 2+dx, y, x] = t[..., 2s + y + dy·s, 2s + x + dx·s]."""
    t = t.contiguous()  # F.pad's output already is; strides then follow from the shape
    b, ch, hp, wp = t.shape
    return t.as_strided((b, ch, 5, 5, h, w), (ch * hp * wp, hp * wp, step * wp, step, wp, 1))


def _level_tap_grid(color, cp, fp, cfp, mp, vp, step: int, use_var: bool, lum_inv_scale):
    """:func:`atrous_level` on the padded tensors, as reductions over a 5×5 tap grid.

    Under torch.compile / export: the taps are a strided view of each padded input and
    the channel sums are spelled out over those views, so that inductor can make a level
    one reduction kernel over the 25 taps (den, the colour numerators and the variance
    share it) instead of ~6 full-image passes per tap. Same maths and order of terms per
    tap as the per-tap loop; the sums over taps are reductions (their float order may
    differ in the last bits). cp, fp, cfp, mp, vp: the padded colour, features, colour
    features, mask and variance of :func:`atrous_level` (the last three may be None);
    other arguments and the result as there.
    """
    b, nc, h, w = color.shape
    pad = 2 * step
    h_grid = torch.tensor(B3_WEIGHTS, dtype=color.dtype, device=color.device)
    h_grid = (h_grid[:, None] * h_grid[None, :])[None]  # 1×5×5 (×h×w by broadcasting)

    def centre(t: torch.Tensor) -> torch.Tensor:
        return t[:, :, pad : pad + h, pad : pad + w, None, None].movedim((-2, -1), (2, 3))

    def sq_dist(t: torch.Tensor) -> torch.Tensor:  # B×5×5×h×w: Σ_channels (t_q − t_p)²
        grid, c0 = _tap_grid(t, step, h, w), centre(t)
        e = None
        for k in range(t.shape[1]):
            d = grid[:, k] - c0[:, k]
            e = d * d if e is None else e + d * d
        return e

    e = sq_dist(fp)
    if cfp is not None:
        if use_var:
            ec = (_tap_grid(cfp, step, h, w)[:, 0] - centre(cfp)[:, 0]).abs() * lum_inv_scale[:, 0, None, None]
        else:
            ec = sq_dist(cfp)
        if mp is not None:
            ec = torch.where(centre(mp)[:, 0] > 0, ec, 0.0)
        e = e + ec
    wq = torch.exp(-e) * h_grid[..., None, None]
    if mp is not None:
        wq = wq * _tap_grid(mp, step, h, w)[:, 0]
    den = wq.sum((1, 2))
    c_grid = _tap_grid(cp, step, h, w)
    num = torch.stack([(wq * c_grid[:, k]).sum((1, 2)) for k in range(nc)], 1)
    safe = den.clamp_min(1e-30)[:, None]
    var = None
    if vp is not None:
        var = _normalised_variance((wq * wq * _tap_grid(vp, step, h, w)[:, 0]).sum((1, 2))[:, None], den[:, None])
    return num / safe, den[:, None], var


def _replicate_pad_into(fp: torch.Tensor, pad: int, h: int, w: int) -> None:
    """Fill the border of ``fp`` (interior already written) by edge replication, in place."""
    fp[..., pad : pad + h, :pad] = fp[..., pad : pad + h, pad : pad + 1]
    fp[..., pad : pad + h, pad + w :] = fp[..., pad : pad + h, pad + w - 1 : pad + w]
    fp[..., :pad, :] = fp[..., pad : pad + 1, :]
    fp[..., pad + h :, :] = fp[..., pad + h - 1 : pad + h, :]


def _level_nograd(
    color: torch.Tensor,
    normal: torch.Tensor,
    position: torch.Tensor,
    step: int,
    scales: tuple[float | torch.Tensor, float | torch.Tensor, float | torch.Tensor],
    workspace: dict[str, torch.Tensor] | None = None,
    bands: bool | None = None,
) -> torch.Tensor:
    """No-grad eager level: the same maths as :func:`atrous_level`, fewer memory passes.

    Eager kernels are memory-bound, so: features are scaled straight into one padded
    buffer (no separate cat/pad passes), per-tap temporaries are preallocated and reused
    through ``out=`` ops, the B3 weight rides on ``alpha``/``value`` of the accumulating
    ops, and the numerator accumulates the *scaled* colour already in the feature buffer
    (divided out at the end). On CPU the image goes in L2-sized row bands and the channel
    sum is a 1×F GEMM. On other devices it is one band (launches, not caches, are the
    cost there) and the squared distance is one ``vector_norm`` pass plus one fused
    ``−‖d‖²`` (d·d then sum would read and write the 9 channels twice); φ's are 0-d
    tensors, so nothing syncs with the host.

    Args:
        color, normal, position: B×C×H×W, B×Gn×H×W, B×Gx×H×W (float32/64, finite).
        scales: (1/√φ_c,i, 1/(s·√φ_n), 1/√φ_x): Python floats on CPU, floats or 0-d
            tensors elsewhere.
        workspace: dict reused across levels of one call. Fresh 100 MB allocations are
            mmap'd and page-faulted on first touch, which cost more than a level's maths.
        bands: the CPU scheme (bands + GEMM) or the other one; default: CPU or not.
    Returns:
        c_{i+1}: B×C×H×W
    """
    b, nc, h, w = color.shape
    gn, gx = normal.shape[1], position.shape[1]
    nf = nc + gn + gx
    pad = 2 * step
    dt, dev = color.dtype, color.device
    cpu = dev.type == "cpu" if bands is None else bands
    ws = {} if workspace is None else workspace

    def buf(key: str, shape: tuple[int, ...]) -> torch.Tensor:
        t = ws.get(key)
        if t is None or t.dim() != len(shape) or any(a < b_ for a, b_ in zip(t.shape, shape)):
            t = torch.empty(shape, dtype=dt, device=dev)
            ws[key] = t
        return t[tuple(slice(0, n_) for n_ in shape)]

    # Allocate the feature buffer once for the widest pad of the call, then view into it.
    mp = max(pad, int(ws.get("max_pad", pad)))  # type: ignore[call-overload]
    fp = buf("feats", (b, nf, h + 2 * mp, w + 2 * mp))[..., : h + 2 * pad, : w + 2 * pad]
    inner = fp[..., pad : pad + h, pad : pad + w]
    torch.mul(color, scales[0], out=inner[:, :nc])
    torch.mul(normal, scales[1], out=inner[:, nc : nc + gn])
    torch.mul(position, scales[2], out=inner[:, nc + gn :])
    _replicate_pad_into(fp, pad, h, w)
    # Ping-pong output buffers: the caller's input colour may be last level's output.
    key = "out_b" if ws.get("last_out") == "out_a" else "out_a"
    ws["last_out"] = key  # type: ignore[assignment]
    out = buf(key, (b, nc, h, w))
    rows = max(1, min(h, _BAND_PIXELS // w)) if cpu else h
    ones = torch.ones((1, nf), dtype=dt, device=dev) if cpu else None
    zero = torch.zeros((), dtype=dt, device=dev)
    d = buf("d", (nf, rows, w))
    e = buf("e", (1, rows, w))
    num = buf("num", (nc, rows, w))
    den = buf("den", (1, rows, w))
    for bi in range(b):
        for r0 in range(0, h, rows):
            th = min(h, r0 + rows) - r0
            dv, ev, nv, dnv = d[:, :th], e[:, :th], num[:, :th], den[:, :th]
            y0 = r0 + pad
            f_c = fp[bi, :, y0 : y0 + th, pad : pad + w]
            nv.zero_()
            dnv.zero_()
            for dy, dx, hq in TAPS:
                y = y0 + dy * step
                x = pad + dx * step
                f_q = fp[bi, :, y : y + th, x : x + w]
                torch.sub(f_q, f_c, out=dv)
                if ones is not None:
                    dv.mul_(dv)
                    torch.mm(ones, dv.view(nf, -1), out=ev.view(1, -1))
                    ev.neg_()
                else:
                    torch.linalg.vector_norm(dv, dim=0, keepdim=True, out=ev)
                    torch.addcmul(zero, ev, ev, value=-1.0, out=ev)
                ev.exp_()
                dnv.add_(ev, alpha=hq)
                nv.addcmul_(ev, f_q[:nc], value=hq)
            dnv.mul_(scales[0])  # undo the colour scaling of the numerator
            torch.div(nv, dnv, out=out[bi, :, r0 : r0 + th])
    return out


# ---------------------------------------------------------------------------------------
# full filter
# ---------------------------------------------------------------------------------------


def _triton_wanted(
    backend: str, tensors: Sequence[torch.Tensor | None], params: Sequence[object] = ()
) -> bool:
    """Whether the fused path runs: images ``tensors`` on CUDA, nothing (φ ``params``
    included) needing a gradient, and triton importable."""
    if backend in ("torch", "compile"):
        return False
    ts = [t for t in tensors if t is not None]
    on_cuda = all(t.is_cuda for t in ts)
    ps = [p for p in params if isinstance(p, torch.Tensor)]
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in ts + ps)
    if backend == "triton":
        # Triton's CPU interpreter (TRITON_INTERPRET=1) lets tests run the kernel on CPU.
        interp = os.environ.get("TRITON_INTERPRET", "0") == "1"
        if not on_cuda and not interp:
            raise ConfigError("backend='triton' needs CUDA tensors")
        if needs_grad:
            raise ConfigError("backend='triton' has no backward; use backend='torch' for gradients")
        from torchpt.denoise import triton_atrous

        if not triton_atrous.available():
            raise ConfigError("backend='triton' requested but triton is not importable")
        return True
    if backend != "auto":
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if not on_cuda or needs_grad or _is_tracing():
        return False
    from torchpt.denoise import triton_atrous

    return triton_atrous.available()


def _torch_level(c, n, x, pc_i, pn_i, px_i, sl_i, var, mask, step: int, tap_step: int):
    """One level of the generic torch path: (c_{i+1}, propagated variance or None).

    pc_i: 0-d φ_c,i (decay applied), pn_i/px_i/sl_i: 0-d φ's of the level; step: s = 2^i
    (it scales the normal term); tap_step: the spacing the taps are read at (see
    :func:`_tap_step`); the rest as in :func:`_filter_torch`. ``backend='compile'``
    compiles this function, not the level loop, so one graph serves every level of a
    step-dynamic shape.
    """
    geom = torch.cat([n * (torch.rsqrt(pn_i) / step), x * torch.rsqrt(px_i)], dim=1)
    if var is None:
        c, _, _ = atrous_level(c, geom, tap_step, color_scale=torch.rsqrt(pc_i), mask=mask)
    else:
        g = _gauss3(var)
        # √0 has an infinite derivative, and a propagated variance of 0 has a zero one:
        # their product would be a NaN gradient. The where makes it 0; values are unchanged.
        pos = g > 0
        lis = 1.0 / (sl_i * torch.where(pos, torch.sqrt(torch.where(pos, g, 1.0)), 0.0) + 1e-6)
        c, _, var = atrous_level(c, geom, tap_step, color_scale=None, lum_inv_scale=lis, variance=var, mask=mask)
    return c, var


def _tap_step(step: int, h: int, w: int) -> int:
    """Tap spacing equivalent to ``step`` on an H×W image: min(step, max(H, W)).

    With replicate borders a tap at ±s or ±2s with s ≥ max(H, W) lands on the border row
    or column whatever s is, so reading it at spacing max(H, W) gives the same pixel; the
    padded buffers (2·spacing on each side) then stay within 5× the image instead of
    growing as 2^L for levels far coarser than the image.
    """
    return min(step, max(h, w))


def _filter_torch(
    c, n, x, pc, pn, px, sl, var, mask, levels: int, color_decay: float, return_levels: bool, nograd: bool = False,
    level=_torch_level,
):  # fmt: skip
    """The torch path's level loop on prepared inputs; returns [c_L] or [c_1 … c_L].

    c: B×C×H×W (finite, demodulated), n/x: guides (finite), pc/pn/px/sl: (L,) φ's in
    [PHI_MIN, PHI_MAX] (φ_c,i = pc[i]·color_decay^i is formed by :func:`decayed_phi_color`),
    var: B×1×H×W luminance variance or None, mask: B×1×H×W validity of c or None.
    ``nograd`` selects the eager no-grad level :func:`_level_nograd` for unmasked levels
    (never under tracing: it writes into preallocated buffers). ``level`` is
    :func:`_torch_level` or its compiled twin.
    """
    results = []
    pc = decayed_phi_color(pc, color_decay)
    inv_sx = torch.rsqrt(px)
    h, w = c.shape[-2:]
    workspace: dict = {"max_pad": 2 * _tap_step(2 ** max(levels - 1, 0), h, w)}
    for i in range(levels):
        s = 2**i
        ts = _tap_step(s, h, w)
        if nograd and mask is None:
            if c.device.type == "cpu":
                scales = (
                    float(pc[i]) ** -0.5,
                    float(pn[i]) ** -0.5 / s,
                    float(px[i]) ** -0.5,
                )
            else:
                scales = (torch.rsqrt(pc[i]), torch.rsqrt(pn[i]) / s, inv_sx[i])
            c = _level_nograd(c, n, x, ts, scales, workspace)
            if return_levels:
                results.append(c.clone())
            continue
        c, var = level(c, n, x, pc[i], pn[i], px[i], sl[i], var, mask, s, ts)
        mask = None  # after level 0 every pixel holds a finite (possibly 0) value
        if return_levels:
            results.append(c)
    return results if return_levels else [c]


# backend='compile': torch.compile of one level (inductor fuses its 25 taps into a few
# kernels), the step a dynamic integer so that levels 1 … L−1 share one graph (level 0,
# with the validity mask, has its own). Compiling the whole level loop instead took 275 s
# on a 2-core CPU at 128², L = 5. Built on first use; if compiling fails (no inductor
# toolchain), a warning is issued once and the eager loop is used from then on.
_COMPILED: dict = {}
#: How ``backend='compile'`` builds a level, read when it first compiles:
#: ``form`` "tap-grid" (:func:`_level_tap_grid`, one reduction over the 25 taps) or
#: "per-tap" (the eager per-tap loop, a chain of pointwise ops for inductor to fuse);
#: ``dynamic`` as in torch.compile (True: one graph for all steps and sizes; None: sizes
#: specialised, the step made dynamic when it changes, so levels 1 … L−1 share a graph).
#: ``scripts/bench_denoise_compile.py`` times the four side by side. On an H100
#: (2026-12-22, 5 levels at 1080p) tap-grid/None took 3.69 ms per call, tap-grid/True
#: 7.53, per-tap/None 8.24, per-tap/True 10.96 (eager: 21.0); tap-grid/None also
#: compiled fastest (17 s cold against 70 s). A new image size compiles again; after
#: the second, sizes are dynamic too.
COMPILE_OPTIONS: dict = {"form": "tap-grid", "dynamic": None}


def _filter_compiled(*args):
    if not _COMPILED.get("failed"):
        try:
            fn = _COMPILED.get("fn")
            if fn is None:
                fn = _COMPILED["fn"] = torch.compile(_torch_level, fullgraph=True, dynamic=COMPILE_OPTIONS["dynamic"])
            return _filter_torch(*args, level=fn)
        except Exception as e:  # noqa: BLE001 - any compiler failure falls back to eager
            _COMPILED["failed"] = True
            warnings.warn(
                f"atrous(backend='compile'): torch.compile failed ({type(e).__name__}: {str(e)[:200]}); "
                "using the eager torch path",
                RuntimeWarning,
                stacklevel=3,
            )
    return _filter_torch(*args)


def check_call(color, normal, position, albedo, variance, levels, filter_size, color_decay, **phis) -> tuple[int, float]:
    """Check :func:`atrous`' arguments (shapes, dtypes, φ's; clear errors naming them) and
    return (L, color_decay) with ``levels``/``filter_size`` resolved (default L = 5)."""
    _check_image("color", color, None, None)
    _check_image("normal", normal, color, None)
    _check_image("position", position, color, None)
    if albedo is not None:
        _check_image("albedo", albedo, color, (1, color.shape[1]))
    if variance is not None:
        _check_image("variance", variance, color, (1, color.shape[1]))
    if levels is not None and filter_size is not None:
        raise ConfigError("pass either levels or filter_size, not both")
    if filter_size is not None:
        levels = levels_for_filter_size(filter_size)
    elif levels is None:
        levels = 5
    levels = check_levels(levels)
    color_decay = check_positive("color_decay", color_decay)
    for name, p in phis.items():
        _check_phi(name, p, levels)
    return levels, color_decay


def atrous(
    color: torch.Tensor,
    normal: torch.Tensor,
    position: torch.Tensor,
    *,
    albedo: torch.Tensor | None = None,
    variance: torch.Tensor | None = None,
    levels: int | None = None,
    filter_size: int | None = None,
    phi_color: float | torch.Tensor = DEFAULT_PHI_COLOR,
    phi_normal: float | torch.Tensor = DEFAULT_PHI_NORMAL,
    phi_position: float | torch.Tensor = DEFAULT_PHI_POSITION,
    color_decay: float = 0.5,
    sigma_luminance: float | torch.Tensor = DEFAULT_SIGMA_LUMINANCE,
    albedo_eps: float = 1e-3,
    return_levels: bool = False,
    backend: str = "auto",
    warn_nonfinite: bool = True,
):
    """Edge-avoiding À-Trous wavelet filter.

    Args:
        color: B×C×H×W linear colour (C ≥ 1, usually 3). NaN/Inf pixels are masked out;
            finite values (after the demodulation) are clamped to ±:data:`MAX_VALUE` (1e28),
            as are the guides and the variance, so that no scaled feature overflows.
        normal: B×3×H×W first-hit normals (unit vectors; any channel count G_n works).
        position: B×3×H×W first-hit world positions (any channel count G_x works).
        albedo: optional B×C×H×W or B×1×H×W first-hit albedo. When given, the filter runs on
            c / max(albedo, albedo_eps) and the result is multiplied back (keeps texture).
        variance: optional B×1×H×W luminance variance, or B×C×H×W per-channel variance, of
            the colour. When given, the colour weight is the SVGF luminance term
            exp(−|l(p) − l(q)| / (σ_l·√(g₃(Var(p))) + ε)) and the variance is propagated
            with squared weights per level; φ_c and color_decay are then unused.
        levels: number of levels L (default 5). Mutually exclusive with ``filter_size``.
        filter_size: picks the smallest L with 4(2^L − 1) + 1 ≥ filter_size.
        phi_color, phi_normal, phi_position: φ_c, φ_n, φ_x > 0; a float, a 0-d tensor or an
            (L,) tensor with one value per level (φ_c,i = phi_color[i] · color_decay^i).
        color_decay: φ_c,i = φ_c · color_decay^i (0.5 as in the original; 1 keeps φ_c fixed).
        sigma_luminance: σ_l of the variance-guided weight (SVGF uses 4).
        albedo_eps: ε of the demodulation.
        return_levels: also return the list [c_1, …, c_L] (each B×C×H×W, remodulated).
        backend: 'auto' (the fused Triton kernels on CUDA when importable and no gradient
            is needed, else torch), 'torch' (always the eager reference path), 'compile'
            (the torch path under ``torch.compile``: the first call per shape compiles for
            tens of seconds; falls back to eager with a warning if compiling fails) or
            'triton'.
        warn_nonfinite: emit :class:`NonFiniteInputWarning` with the count of non-finite
            colour pixels (eager mode only; it needs a device sync).

    Returns:
        B×C×H×W tensor in ``color``'s dtype, or ``(output, levels_list)`` if ``return_levels``.
    """
    levels, color_decay = check_call(
        color, normal, position, albedo, variance, levels, filter_size, color_decay,
        phi_color=phi_color, phi_normal=phi_normal, phi_position=phi_position, sigma_luminance=sigma_luminance,
    )  # fmt: skip

    three = color.shape[1] == 3 and normal.shape[1] == 3 and position.shape[1] == 3
    if backend == "triton" and (variance is not None or not three):
        raise ConfigError("backend='triton' covers 3-channel colour/normal/position without variance; use 'auto' or 'torch'")
    phis = (phi_color, phi_normal, phi_position)
    # The φ's count for the gradient check: a learnable ATrous must not silently lose them.
    if levels > 0 and variance is None and three and _triton_wanted(backend, (color, normal, position, albedo), phis):
        from torchpt.denoise import triton_atrous

        coef = triton_atrous.coefficients(*phis, color_decay, levels, color.device)
        outs, bad = triton_atrous.atrous_fused(
            color, normal, position, albedo, coef,
            albedo_eps=albedo_eps, return_levels=return_levels, count=warn_nonfinite and not _is_tracing(),
        )  # fmt: skip
        if bad is not None:
            n_bad = int(bad)  # the one host sync: on CUDA it waits for the pack kernel only
            if n_bad:
                _warn_nonfinite(n_bad)
        return _Result(outs[-1], outs) if return_levels else outs[-1]

    out_dtype = color.dtype
    # float64 stays float64 (gradcheck); everything else is filtered in float32.
    wdt = torch.float64 if color.dtype == torch.float64 else torch.float32
    dev = color.device

    c = color.to(wdt)
    finite = torch.isfinite(c).all(dim=1, keepdim=True)
    tracing = _is_tracing()
    if tracing:
        any_bad = True  # no data-dependent branch under compile/export: always mask level 0
    else:
        n_bad = int((~finite).sum())
        any_bad = n_bad > 0
        if any_bad and warn_nonfinite:
            _warn_nonfinite(n_bad)
    c = torch.where(finite, c, torch.zeros((), device=dev, dtype=wdt)) if any_bad else c
    mask = finite.to(wdt) if any_bad else None
    n = _guide(normal, wdt)
    x = _guide(position, wdt)

    a = None
    if albedo is not None:
        a = torch.nan_to_num(albedo.to(wdt), nan=1.0, posinf=1.0, neginf=1.0).clamp_min(albedo_eps)
        c = c / a  # c/ε may overflow to ±inf: the clamp below brings it back
    c = c.clamp(-MAX_VALUE, MAX_VALUE)

    var = None
    if variance is not None:
        var = torch.nan_to_num(variance.to(wdt), nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0.0)
        if a is not None:
            var = var / (a * a) if var.shape[1] == a.shape[1] else var / _luminance(a) ** 2
        var = _luminance_variance(var, c.shape[1]).clamp_max(MAX_VALUE)
        if mask is not None:
            var = var * mask

    if levels == 0:
        out = c * a if a is not None else c
        out = out.to(out_dtype)
        return _Result(out, []) if return_levels else out

    pc = _per_level("phi_color", phi_color, levels, dev, wdt)
    pn = _per_level("phi_normal", phi_normal, levels, dev, wdt)
    px = _per_level("phi_position", phi_position, levels, dev, wdt)
    sl = _per_level("sigma_luminance", sigma_luminance, levels, dev, wdt)

    grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (c, n, x, pc, pn, px, sl) + ((a,) if a is not None else ())
    )
    args = (c, n, x, pc, pn, px, sl, var, mask, levels, color_decay, return_levels)
    if backend == "compile" and not tracing:
        results = _filter_compiled(*args)
    else:
        results = _filter_torch(*args, nograd=not grad and not tracing and var is None)

    def finish(t: torch.Tensor) -> torch.Tensor:
        t = t * a if a is not None else t
        return t.to(out_dtype)

    if return_levels:
        lv = [finish(t) for t in results]
        return _Result(lv[-1], lv)
    return finish(results[-1])
