"""Tone mapping and sRGB transfer functions (used by the film and the denoise CLI).

Every function accepts a torch tensor or a numpy array and returns the same kind.
Non-finite values map to 0 so a stray NaN never reaches an 8-bit PNG.
"""

from __future__ import annotations

import numpy as np
import torch

from torchpt.errors import ConfigError

__all__ = ["tonemap", "check_tonemap", "srgb_to_linear", "linear_to_srgb", "TONEMAP_MODES", "MAX_EXPOSURE"]

TONEMAP_MODES = ("clamp", "reinhard", "aces")
# Stops either way; 2^64 is far past any real scene's range, and float32 holds it.
MAX_EXPOSURE = 64.0


def check_tonemap(mode: str, exposure: float) -> None:
    """Raise :class:`ConfigError` unless ``mode`` is a tone-mapping mode and ``exposure``
    a finite number of stops within ±:data:`MAX_EXPOSURE`."""
    if mode not in TONEMAP_MODES:
        raise ConfigError(f"tonemap mode must be one of {', '.join(TONEMAP_MODES)}, got {mode!r}")
    try:
        e = float(exposure)
    except (TypeError, ValueError):
        raise ConfigError(f"exposure must be a number of stops, got {exposure!r}") from None
    if not -MAX_EXPOSURE <= e <= MAX_EXPOSURE:  # also false for NaN
        raise ConfigError(f"exposure must be a finite number of stops in [-{MAX_EXPOSURE:g}, {MAX_EXPOSURE:g}], "
                          f"got {exposure!r}")


def _lib(x):
    return torch if isinstance(x, torch.Tensor) else np


def linear_to_srgb(x):
    """IEC 61966-2-1 sRGB encoding of linear values in [0, 1] (clamped first)."""
    lib = _lib(x)
    x = lib.clip(x, 0.0, 1.0) if lib is np else x.clamp(0.0, 1.0)
    lo = x * 12.92
    hi = 1.055 * lib.maximum(x, lib.full_like(x, 0.0031308)) ** (1.0 / 2.4) - 0.055
    return lib.where(x <= 0.0031308, lo, hi)


def srgb_to_linear(x):
    """Inverse of :func:`linear_to_srgb` for encoded values in [0, 1]."""
    lib = _lib(x)
    x = lib.clip(x, 0.0, 1.0) if lib is np else x.clamp(0.0, 1.0)
    lo = x / 12.92
    hi = ((x + 0.055) / 1.055) ** 2.4
    return lib.where(x <= 0.04045, lo, hi)


def tonemap(linear, mode: str = "clamp", exposure: float = 0.0):
    """Map linear HDR H×W×3 (or any shape) to sRGB-encoded values in [0, 1].

    Args:
        linear: tensor or array of linear radiance.
        mode: 'clamp' (clip to 1), 'reinhard' (x / (1 + x)) or 'aces' (Narkowicz 2015 fit).
        exposure: stops; the input is scaled by 2^exposure first.
    """
    check_tonemap(mode, exposure)
    lib = _lib(linear)
    if lib is np:
        x = np.nan_to_num(np.asarray(linear, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        x = np.maximum(x, 0.0) * np.float32(2.0**exposure)
    else:
        x = torch.nan_to_num(linear.float(), nan=0.0, posinf=0.0, neginf=0.0).clamp_min(0.0) * (2.0**exposure)
    if mode == "reinhard":
        x = x / (1.0 + x)
    elif mode == "aces":
        x = (x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14)
    return linear_to_srgb(x)
