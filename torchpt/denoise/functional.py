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
of three), which is also what the fused CUDA kernel does. With ``features="normalized"``
(the default) the inputs and φ's are first made scale-free by
:func:`torchpt.denoise.features.normalize`; the formula above is then applied unchanged.

One reference and one fast path per device:

* :func:`atrous_level` is the reference (plain torch, differentiable, any device).
* On the CPU, without autograd, in float32 (``backend="auto"``), each level's sums run
  in C (:mod:`.cpu_level`, built with the system's compiler on first use; where none
  works, the reference runs).
* On CUDA, without autograd, the fused Triton kernel (:mod:`.triton_atrous`) runs, for
  per-level and per-pixel φ's alike (and the per-pixel ``blend`` across the levels).

Half-precision inputs are filtered in float32 (exp of a large negative exponent
underflows cleanly to 0 there, never to NaN) and cast back at the end.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch.profiler import record_function

from torchpt.denoise import features as feat
from torchpt.denoise.params import (
    BACKENDS,
    FEATURES,
    MAX_VALUE,
    PHI_MAX,
    PHI_MIN,
    check_positive,
    decayed_phi_color,
    resolve_levels,
)
from torchpt.denoise.level import atrous_level, gauss3 as _gauss3, luminance as _luminance
from torchpt.denoise.level import luminance_variance as _luminance_variance
from torchpt.denoise.settings import DenoiseSettings
from torchpt.errors import ConfigError, ShapeError

__all__ = ["atrous", "atrous_level", "check_call", "count_nonfinite", "NonFiniteInputWarning"]



class NonFiniteInputWarning(RuntimeWarning):
    """Emitted when the colour input holds NaN/Inf pixels (they are masked, never spread)."""


class _Result(NamedTuple):
    output: torch.Tensor
    levels: list[torch.Tensor]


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
    """A φ is a positive finite number, or a tensor of shape (), (1,), (≥ levels,) or a
    per-pixel map B×(≥ levels)×H×W (its B, H, W are checked against the colour by
    :func:`check_call`)."""
    if isinstance(phi, torch.Tensor):
        if phi.dim() == 4:
            if phi.shape[1] < levels:
                raise ShapeError(f"{name}: a per-pixel map needs B×{levels}×H×W (one plane per level), "
                                 f"got shape {tuple(phi.shape)}")
        elif phi.numel() != 1 and (phi.dim() != 1 or phi.shape[0] < levels):
            raise ShapeError(f"{name}: expected a scalar, a ({levels},) tensor or a B×{levels}×H×W map, "
                             f"got shape {tuple(phi.shape)}")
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
    """φ as a (levels,) tensor (or a B×levels×H×W map) clamped to [PHI_MIN, PHI_MAX]: a
    scalar is broadcast, a (levels,) tensor or a map is used per level (its values are
    not checked here: that would sync)."""
    _check_phi(name, phi, levels)
    if isinstance(phi, torch.Tensor):
        t = phi.to(device=device, dtype=dtype)
        if t.dim() == 4:
            return t[:, :levels].clamp(PHI_MIN, PHI_MAX)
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



def _is_tracing() -> bool:
    compiler = getattr(torch, "compiler", None)
    if compiler is None:
        return False
    if getattr(compiler, "is_compiling", lambda: False)():
        return True
    return bool(getattr(compiler, "is_exporting", lambda: False)())




# ---------------------------------------------------------------------------------------
# full filter
# ---------------------------------------------------------------------------------------


def triton_wanted(
    backend: str, tensors: Sequence[torch.Tensor | None], params: Sequence[object] = ()
) -> bool:
    """Whether the fused path runs: images ``tensors`` on CUDA, nothing (φ ``params``
    included) needing a gradient, and triton importable."""
    if backend == "torch":
        return False
    ts = [t for t in tensors if t is not None]
    on_cuda = all(t.is_cuda for t in ts)
    ps = [p for p in params if isinstance(p, torch.Tensor)]
    needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in ts + ps)
    from torchpt.denoise import triton_atrous

    if backend == "triton":
        # Triton's own CPU interpreter (TRITON_INTERPRET=1) lets tests run the kernel on CPU.
        interp = os.environ.get("TRITON_INTERPRET", "0") == "1"
        if not on_cuda and not interp:
            raise ConfigError("backend='triton' needs CUDA tensors")
        if needs_grad:
            raise ConfigError("backend='triton' has no backward; use backend='torch' for gradients")
        if not triton_atrous.available():
            raise ConfigError("backend='triton' requested but triton is not importable")
        return True
    if backend != "auto":
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return on_cuda and not needs_grad and not _is_tracing() and triton_atrous.available()


def _torch_level(c, nx, groups, pc_i, pn_i, px_i, sl_i, var, mask, step: int, tap_step: int, fast: bool):
    """One level of the torch path: (c_{i+1}, propagated variance or None).

    nx: the guides [n, x] stacked once for every level, ``groups`` their channel counts;
    each level weighs the groups' squared distances by its own scales.

    pc_i: φ_c,i (decay applied), pn_i/px_i/sl_i: φ's of the level, each 0-d or a
    B×1×H×W per-pixel map (any map puts the level on the per-pixel form of
    :func:`atrous_level`, where p's own φ's weigh its taps); step: s = 2^i (it scales
    the normal term); tap_step: the spacing the taps are read at (see
    :func:`_tap_step`); fast: the C level where it applies (:func:`atrous_level`); the
    rest as in :func:`_filter_torch`.
    """
    if any(t.dim() == 4 for t in (pc_i, pn_i, px_i, sl_i)):
        return _torch_level_maps(c, nx, groups, pc_i, pn_i, px_i, sl_i, var, mask, step, tap_step, fast)
    geo = dict(geometry_groups=groups, geometry_scales=(1.0 / (pn_i * step * step), 1.0 / px_i))
    if var is None:
        c, _, _ = atrous_level(c, nx, tap_step, color_scale=torch.rsqrt(pc_i), mask=mask, fast=fast, **geo)
    else:
        g = _gauss3(var)
        # √0 has an infinite derivative, and a propagated variance of 0 has a zero one:
        # their product would be a NaN gradient. The where makes it 0; values are unchanged.
        pos = g > 0
        lis = 1.0 / (sl_i * torch.where(pos, torch.sqrt(torch.where(pos, g, 1.0)), 0.0) + 1e-6)
        c, _, var = atrous_level(c, nx, tap_step, color_scale=None, lum_inv_scale=lis, variance=var, mask=mask,
                                 fast=fast, **geo)
    return c, var


def _torch_level_maps(c, nx, groups, pc_i, pn_i, px_i, sl_i, var, mask, step: int, tap_step: int, fast: bool):
    """:func:`_torch_level` with per-pixel φ maps (0-d φ's broadcast)."""
    b, _, h, w = c.shape

    def full(t):
        return t.expand(b, 1, h, w) if t.dim() == 4 else t.reshape(1, 1, 1, 1).expand(b, 1, h, w)

    inv = torch.cat([1.0 / full(pc_i), 1.0 / full(pn_i), 1.0 / full(px_i)], dim=1)
    lis = None
    if var is not None:
        g = _gauss3(var)
        pos = g > 0
        lis = 1.0 / (full(sl_i) * torch.where(pos, torch.sqrt(torch.where(pos, g, 1.0)), 0.0) + 1e-6)
    c, _, var = atrous_level(c, nx, tap_step, color_scale=None, lum_inv_scale=lis, variance=var, mask=mask,
                             pixel_inv_phi=inv, geometry_groups=groups, geometry_scales=(1.0 / (step * step), 1.0),
                             fast=fast)
    return c, var


def _tap_step(step: int, h: int, w: int) -> int:
    """Tap spacing equivalent to ``step`` on an H×W image: min(step, max(H, W)).

    With replicate borders a tap at ±s or ±2s with s ≥ max(H, W) lands on the border row
    or column whatever s is, so reading it at spacing max(H, W) gives the same pixel; the
    padded buffers (2·spacing on each side) then stay within 5× the image instead of
    growing as 2^L for levels far coarser than the image.
    """
    return min(step, max(h, w))


def _filter_torch(c, n, x, pc, pn, px, sl, var, mask, levels: int, color_decay: float, return_levels: bool,
                  fast: bool = False):
    """The torch path's level loop on prepared inputs; returns [c_L] or [c_1 … c_L].

    c: B×C×H×W (finite, demodulated), n/x: guides (finite), pc/pn/px/sl: (L,) φ's or
    B×L×H×W per-pixel maps in [PHI_MIN, PHI_MAX] (φ_c,i = pc[i]·color_decay^i is formed by :func:`decayed_phi_color`),
    var: B×1×H×W luminance variance or None, mask: B×1×H×W validity of c or None; fast:
    the C level on the CPU where it applies.
    """
    results = []
    pc = decayed_phi_color(pc, color_decay)
    h, w = c.shape[-2:]
    nx, groups = torch.cat([n, x], dim=1), (n.shape[1], x.shape[1])

    def at(p: torch.Tensor, i: int) -> torch.Tensor:
        return p[:, i : i + 1] if p.dim() == 4 else p[i]

    for i in range(levels):
        s = 2**i
        with record_function("atrous:level"):
            c, var = _torch_level(c, nx, groups, at(pc, i), at(pn, i), at(px, i), at(sl, i), var, mask, s,
                                  _tap_step(s, h, w), fast)
        mask = None  # after level 0 every pixel holds a finite (possibly 0) value
        if return_levels:
            results.append(c)
    return results if return_levels else [c]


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
    levels = resolve_levels(levels, filter_size)
    color_decay = check_positive("color_decay", color_decay)
    for name, p in phis.items():
        _check_phi(name, p, levels)
        if isinstance(p, torch.Tensor) and p.dim() == 4:
            _check_image(name, p, color, None)
    return levels, color_decay


def _phi_value(v):
    """A settings φ (number or tuple) as :func:`atrous` takes it."""
    return torch.tensor(v, dtype=torch.float64) if isinstance(v, tuple) else v


def atrous(
    color: torch.Tensor,
    normal: torch.Tensor,
    position: torch.Tensor,
    *,
    albedo: torch.Tensor | None = None,
    variance: torch.Tensor | None = None,
    settings: DenoiseSettings | None = None,
    levels: int | None = None,
    filter_size: int | None = None,
    features: str | None = None,
    phi_color: float | torch.Tensor | None = None,
    phi_normal: float | torch.Tensor | None = None,
    phi_position: float | torch.Tensor | None = None,
    color_decay: float | None = None,
    sigma_luminance: float | torch.Tensor | None = None,
    albedo_eps: float | None = None,
    backend: str | None = None,
    return_levels: bool = False,
    warn_nonfinite: bool = True,
    blend: torch.Tensor | None = None,
):
    """Edge-avoiding À-Trous wavelet filter.

    Every option left None is taken from ``settings`` (default: :class:`DenoiseSettings`'
    defaults), so ``atrous(c, n, x, settings=s)`` is the filter ``s`` describes and a
    keyword overrides one field. ``levels``/``filter_size`` given here replace both of
    the settings' (give one).

    Args:
        color: B×C×H×W linear colour (C ≥ 1, usually 3). NaN/Inf pixels are masked out;
            finite values (after the demodulation) are clamped to ±:data:`MAX_VALUE` (1e28),
            as are the guides and the variance, so that no scaled feature overflows.
        normal: B×3×H×W first-hit normals (unit vectors, 0 where nothing was hit; any
            channel count G_n works).
        position: B×3×H×W first-hit world positions (any channel count G_x works).
        albedo: optional B×C×H×W or B×1×H×W first-hit albedo. When given, the filter runs on
            c / max(albedo, albedo_eps) and the result is multiplied back (keeps texture).
            (Unlike :func:`~torchpt.denoise.denoise_image`, ``atrous`` uses whatever it is
            given: ``settings.demodulate_albedo`` / ``use_variance`` are not consulted.)
        variance: optional B×1×H×W luminance variance, or B×C×H×W per-channel variance, of
            the colour. When given, the colour weight is the SVGF luminance term
            exp(−|l(p) − l(q)| / (σ_l·√(g₃(Var(p))) + ε)) and the variance is propagated
            with squared weights per level; φ_c and color_decay are then unused.
        features: "normalized" (scale-free distances, see :mod:`torchpt.denoise.features`)
            or "raw" (the formula of the module doc on the inputs as they are).
        phi_color, phi_normal, phi_position: φ_c, φ_n, φ_x > 0; a float, a 0-d tensor, an
            (L,) tensor with one value per level (φ_c,i = phi_color[i] · color_decay^i) or a
            B×(≥ L)×H×W per-pixel map (plane i: level i; pixel p weighs its taps with its
            own φ's).
        color_decay: φ_c,i = φ_c · color_decay^i (0.5 as in the original; 1 keeps φ_c fixed).
        sigma_luminance: σ_l of the variance-guided weight (SVGF uses 4).
        albedo_eps: ε of the demodulation.
        return_levels: also return the list [c_1, …, c_L] (each B×C×H×W, remodulated).
        blend: optional B×(L+1)×H×W per-pixel weights w_0 … w_L: the output is then
            w_0·c_0 + Σ_i w_i·c_i, c_0 the input colour with NaN/Inf → 0 and c_i the level-i
            output (remodulated); the weights are used as given (the learned model's are a
            softmax). Not with ``return_levels``.
        backend: 'auto' (the fused Triton kernel on CUDA when importable and no gradient
            is needed, else the torch reference), 'torch' (always the reference) or
            'triton' (the fused kernel or an error). Both take per-level and per-pixel
            φ's and ``blend``.
        warn_nonfinite: emit :class:`NonFiniteInputWarning` with the count of non-finite
            colour pixels (eager mode only; it needs a device sync).

    Returns:
        B×C×H×W tensor in ``color``'s dtype, or ``(output, levels_list)`` if ``return_levels``.
    """
    if settings is None:
        settings = DenoiseSettings()
    elif not isinstance(settings, DenoiseSettings):
        raise ConfigError(f"settings must be a DenoiseSettings, got {type(settings).__name__}")
    if levels is None and filter_size is None:
        levels = settings.levels
    features = settings.features if features is None else features
    if features not in FEATURES:
        raise ConfigError(f"features must be one of {FEATURES}, got {features!r}")
    given = dict(phi_color=phi_color, phi_normal=phi_normal, phi_position=phi_position, sigma_luminance=sigma_luminance)
    base = settings if features == settings.features else dataclasses.replace(settings, features=features)
    phis = {k: _phi_value(base.phi(k) if v is None else v) for k, v in given.items()}
    color_decay = settings.color_decay if color_decay is None else color_decay
    albedo_eps = settings.albedo_eps if albedo_eps is None else albedo_eps
    backend = settings.backend if backend is None else backend
    levels, color_decay = check_call(color, normal, position, albedo, variance, levels, filter_size, color_decay, **phis)
    check_positive("albedo_eps", albedo_eps)
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if blend is not None:
        _check_image("blend", blend, color, (levels + 1,))
        if return_levels:
            raise ConfigError("pass blend or return_levels, not both")
    run = dict(levels=levels, color_decay=color_decay, backend=backend, warn_nonfinite=warn_nonfinite)
    if features == "raw" or levels == 0:
        return _filter(color, normal, position, albedo, variance, albedo_eps=albedo_eps, return_levels=return_levels,
                       blend=blend, blend_base=color, **phis, **run)

    wdt = torch.float64 if color.dtype == torch.float64 else torch.float32
    c = color.to(wdt)
    px = _per_level("phi_position", phis["phi_position"], levels, c.device, wdt)
    nz = feat.normalize(c, normal.to(wdt), position.to(wdt), None if albedo is None else albedo.to(wdt), px,
                        albedo_eps=albedo_eps)
    guides = dict(albedo=nz.albedo, albedo_eps=PHI_MIN, phi_normal=phis["phi_normal"])
    # The firefly pre-pass: a colour-blind (φ_c at its bound), geometry-guided local mean.
    pre = min(levels, feat.FIREFLY_LEVELS)
    mean = _filter(feat.neighbour_clamp(c), nz.normal, nz.position, variance=None, phi_color=PHI_MAX, phi_position=nz.phi_position[:, :pre] if nz.phi_position.dim() == 4 else nz.phi_position[:pre],
                   sigma_luminance=phis["sigma_luminance"], return_levels=False,
                   **{**run, "levels": pre, "color_decay": 1.0, "warn_nonfinite": False}, **guides)
    c = feat.clamp_fireflies(c, mean)
    out = _filter(c, nz.normal, nz.position, variance=variance, phi_color=phis["phi_color"], phi_position=nz.phi_position,
                  sigma_luminance=phis["sigma_luminance"], return_levels=return_levels, blend=blend, blend_base=color,
                  **run, **guides)
    if return_levels:
        return _Result(out.output.to(color.dtype), [t.to(color.dtype) for t in out.levels])
    return out.to(color.dtype)


def _filter(color, normal, position, albedo, variance, *, levels: int, phi_color, phi_normal, phi_position,
            color_decay: float, sigma_luminance, albedo_eps: float, return_levels: bool, backend: str,
            warn_nonfinite: bool, blend=None, blend_base=None):
    """The formula of the module doc on checked arguments: the fused path or the reference.
    ``blend``: B×(L+1)×H×W weights of ``blend_base`` (c_0, NaN/Inf → 0) and the levels."""
    three = color.shape[1] == 3 and normal.shape[1] == 3 and position.shape[1] == 3
    if backend == "triton" and (variance is not None or not three):
        raise ConfigError("backend='triton' covers 3-channel colour/normal/position without variance; use 'auto' or 'torch'")
    phis = (phi_color, phi_normal, phi_position)
    images = (color, normal, position, albedo, blend, blend_base)
    # The φ's count for the gradient check: a learnable ATrous must not silently lose them.
    if levels > 0 and variance is None and three and triton_wanted(backend, images, phis):
        from torchpt.denoise import triton_atrous

        b, _, h, w = color.shape
        if any(isinstance(p, torch.Tensor) and p.dim() == 4 for p in phis):
            coef = triton_atrous.pixel_factors(*phis, color_decay, levels, b, h, w, color.device)
        else:
            coef = triton_atrous.coefficients(*phis, color_decay, levels, color.device)
        with record_function("atrous:fused"):
            outs, bad = triton_atrous.atrous_fused(
                color, normal, position, albedo, coef, albedo_eps=albedo_eps, return_levels=return_levels,
                count=warn_nonfinite and not _is_tracing(), blend=blend, blend_base=blend_base,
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

    def remodulated(t: torch.Tensor) -> torch.Tensor:
        return t * a if a is not None else t

    def finish(t: torch.Tensor) -> torch.Tensor:
        return remodulated(t).to(out_dtype)

    if levels == 0:
        results = []
    else:
        pc = _per_level("phi_color", phi_color, levels, dev, wdt)
        pn = _per_level("phi_normal", phi_normal, levels, dev, wdt)
        px = _per_level("phi_position", phi_position, levels, dev, wdt)
        sl = _per_level("sigma_luminance", sigma_luminance, levels, dev, wdt)
        results = _filter_torch(c, n, x, pc, pn, px, sl, var, mask, levels, color_decay,
                                return_levels or blend is not None, fast=backend == "auto")
    if blend is not None:
        wb = blend.to(wdt)
        out = wb[:, :1] * torch.nan_to_num(blend_base.to(wdt), nan=0.0, posinf=0.0, neginf=0.0)
        for i, t in enumerate(results):
            out = out + wb[:, i + 1 : i + 2] * remodulated(t)
        return out.to(out_dtype)
    if levels == 0:
        out = finish(c)
        return _Result(out, []) if return_levels else out
    if return_levels:
        lv = [finish(t) for t in results]
        return _Result(lv[-1], lv)
    return finish(results[-1])
