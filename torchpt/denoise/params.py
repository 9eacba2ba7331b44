"""Constants and argument rules of the À-Trous denoiser, shared by every module of
``torchpt.denoise`` (a leaf: it imports nothing of the package, so the modules above it
import downwards only)."""

from __future__ import annotations

import math

import torch

from torchpt.errors import ConfigError

__all__ = [
    "B3_WEIGHTS", "TAPS", "DEFAULT_LEVELS", "DEFAULT_PHI_COLOR", "DEFAULT_PHI_NORMAL", "DEFAULT_PHI_POSITION",
    "DEFAULT_SIGMA_LUMINANCE", "MAX_LEVELS", "MAX_FILTER_SIZE", "PHI_MIN", "PHI_MAX", "MAX_VALUE", "BACKENDS",
    "FEATURES", "levels_for_filter_size", "filter_size_for_levels", "resolve_levels", "check_levels",
    "check_positive", "decay_factors", "decay_factors_on", "decayed_phi_color",
]

#: 1-D B3-spline weights; the 5×5 kernel is their outer product.
B3_WEIGHTS = (1.0 / 16.0, 1.0 / 4.0, 3.0 / 8.0, 1.0 / 4.0, 1.0 / 16.0)
#: The 25 taps as (dy, dx, h) with h = k[dy+2]·k[dx+2]; the centre tap is (0, 0, 9/64).
TAPS: tuple[tuple[int, int, float], ...] = tuple(
    (dy, dx, B3_WEIGHTS[dy + 2] * B3_WEIGHTS[dx + 2]) for dy in range(-2, 3) for dx in range(-2, 3)
)

#: Levels when neither ``levels`` nor ``filter_size`` is given (a 125-pixel footprint).
DEFAULT_LEVELS = 5
# The raw-φ defaults (features="raw"): for torchpt's G-buffer, linear HDR colour around
# 0..1, unit normals, world positions in a ~10-unit Cornell box. The scale-free defaults
# of features="normalized" live in torchpt.denoise.features. See docs/denoiser.md.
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

#: Values of ``backend``: "auto" (the fused Triton kernel on CUDA when it applies, else
#: the torch reference), "torch" (always the reference), "triton" (the kernel or an error).
BACKENDS = ("auto", "torch", "triton")
#: Values of ``features``: "normalized" (scale-free feature distances, the default) or
#: "raw" (the original formula: φ's in the units of the inputs).
FEATURES = ("normalized", "raw")


def filter_size_for_levels(levels: int) -> int:
    """Footprint in pixels of L levels: 4(2^L − 1) + 1."""
    return 4 * (2**levels - 1) + 1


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


def check_levels(levels: object, name: str = "levels") -> int:
    """``levels`` as an int in [0, MAX_LEVELS]; ConfigError naming ``name`` otherwise."""
    if isinstance(levels, bool) or not isinstance(levels, int) or not 0 <= levels <= MAX_LEVELS:
        raise ConfigError(f"{name} must be an integer from 0 to {MAX_LEVELS}, got {levels!r}")
    return levels


def resolve_levels(levels: int | None, filter_size: int | None, prefix: str = "") -> int:
    """The one rule for the number of levels: ``filter_size`` picks the smallest L whose
    footprint covers it, ``levels`` gives L directly (both only if they agree), neither
    gives :data:`DEFAULT_LEVELS`. ``prefix`` ("denoise.") goes before the key names in
    the ConfigErrors."""
    if filter_size is not None:
        fs = filter_size
        if not prefix:
            levels_for_filter_size(fs)  # its own messages, as the functions have always given
        if isinstance(fs, bool) or not isinstance(fs, int) or not 1 <= fs <= MAX_FILTER_SIZE:
            raise ConfigError(f"{prefix}filter_size must be an integer from 1 to {MAX_FILTER_SIZE} "
                              f"(the footprint of {MAX_LEVELS} levels), got {fs!r}")
        picked = levels_for_filter_size(fs)
        if levels is not None and levels != picked:
            raise ConfigError(f"give {prefix}levels or {prefix}filter_size, not both (got levels={levels!r}, "
                              f"filter_size={fs!r}, which picks {picked} levels)")
        return picked
    return DEFAULT_LEVELS if levels is None else check_levels(levels, f"{prefix}levels")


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


def decay_factors_on(color_decay: float, n: int, device: torch.device) -> torch.Tensor:
    """:func:`decay_factors` as a (n,) float64 tensor made on ``device`` (no host→device
    copy, which on CUDA would wait for the stream). The limits keep every factor finite
    and non-zero, so a clamped φ's gradient is 0, never 0·inf."""
    lim = PHI_MAX / PHI_MIN
    i = torch.arange(n, device=device, dtype=torch.float64)
    return torch.pow(float(color_decay), i).clamp(1.0 / lim, lim)


def decayed_phi_color(pc: torch.Tensor, color_decay: float) -> torch.Tensor:
    """φ_c,i = φ_c[i] · color_decay^i for a (L,) tensor ``pc`` (or a B×L×H×W map), clamped to [PHI_MIN, PHI_MAX].

    The product is formed in float64 (the factors span 1e-40 … 1e40) and cast back, so
    gradients to ``pc`` stay finite; in range, and for decays that are powers of two, the
    result equals ``pc * color_decay**i`` exactly.
    """
    if pc.dim() == 4:  # a per-pixel map B×L×H×W: the factor per level plane
        f = decay_factors_on(color_decay, pc.shape[1], pc.device).view(1, -1, 1, 1)
        return (pc.to(torch.float64) * f).clamp(PHI_MIN, PHI_MAX).to(pc.dtype)
    f = decay_factors_on(color_decay, pc.shape[0], pc.device)
    return (pc.to(torch.float64) * f).clamp(PHI_MIN, PHI_MAX).to(pc.dtype)
