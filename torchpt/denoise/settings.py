"""Denoiser settings as a dataclass (for the render config) and an H×W×C convenience call."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from torchpt.denoise.functional import (
    BACKENDS,
    DEFAULT_PHI_COLOR,
    DEFAULT_PHI_NORMAL,
    DEFAULT_PHI_POSITION,
    DEFAULT_SIGMA_LUMINANCE,
    MAX_FILTER_SIZE,
    MAX_LEVELS,
    atrous,
    check_levels,
    check_positive,
    levels_for_filter_size,
)
from torchpt.errors import ConfigError, ShapeError

__all__ = ["DenoiseSettings", "denoise_image"]


@dataclass(frozen=True)
class DenoiseSettings:
    """Parameters of the À-Trous denoiser; YAML keys map one-to-one onto these fields.

    Attributes:
        levels: number of levels L, 0 … 16 (MAX_LEVELS). Default 5. Give either ``levels``
            or ``filter_size`` (or both only if they agree); with ``filter_size`` this field
            is set to the L it picks, so :meth:`to_dict` (and the EXR header written from
            it) records the L used.
        filter_size: if set, the smallest L with 4(2^L − 1) + 1 ≥ filter_size
            (1 … 262141, the footprint of 16 levels).
        phi_color: φ_c, colour edge-stopping (squared linear-colour distance). Default 4.0.
        phi_normal: φ_n, normal edge-stopping (squared unit-normal distance / s²). Default 0.1.
        phi_position: φ_x, position edge-stopping (squared world distance). Default 0.1.
            Each φ (and ``sigma_luminance``) is one number, or a list of ``levels``
            numbers, one per level (what ``torchpt train-denoiser`` learns with
            ``per_level``); lists are stored as tuples.
        color_decay: φ_c,i = φ_c · color_decay^i. Default 0.5.
            The φ's, color_decay and sigma_luminance must be finite and > 0; the filter
            clamps each φ (φ_c,i after the decay) to [1e-20, 1e20] (see
            :data:`~torchpt.denoise.functional.PHI_MIN`), where its weights are already 0 or 1.
        demodulate_albedo: filter colour / albedo and multiply back. Default True when an
            albedo AOV is available (it keeps texture detail; see docs/denoiser.md).
        use_variance: use the SVGF variance-guided colour weight when a variance AOV is given.
        sigma_luminance: σ_l of that weight. Default 4.
        backend: 'auto' | 'torch' | 'compile' | 'triton' (see :func:`atrous`).
    """

    levels: int | None = None
    filter_size: int | None = None
    phi_color: float | tuple[float, ...] = DEFAULT_PHI_COLOR
    phi_normal: float | tuple[float, ...] = DEFAULT_PHI_NORMAL
    phi_position: float | tuple[float, ...] = DEFAULT_PHI_POSITION
    color_decay: float = 0.5
    demodulate_albedo: bool = True
    use_variance: bool = False
    sigma_luminance: float | tuple[float, ...] = DEFAULT_SIGMA_LUMINANCE
    backend: str = "auto"

    def __post_init__(self) -> None:
        check_positive("denoise.color_decay", self.color_decay)
        for name in PER_LEVEL_FIELDS:
            value = getattr(self, name)
            if isinstance(value, (list, tuple)):
                # frozen: a tuple keeps the settings hashable and comparable
                object.__setattr__(self, name, tuple(check_positive(f"denoise.{name}[{i}]", v)
                                                     for i, v in enumerate(value)))
            else:
                check_positive(f"denoise.{name}", value)
        for name in ("demodulate_albedo", "use_variance"):
            # Any other value would be read by its truth: the string "no" would switch it on.
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"denoise.{name} must be true or false, got {getattr(self, name)!r}")
        if self.filter_size is not None:
            fs = self.filter_size
            if isinstance(fs, bool) or not isinstance(fs, int) or not 1 <= fs <= MAX_FILTER_SIZE:
                raise ConfigError(
                    f"denoise.filter_size must be an integer from 1 to {MAX_FILTER_SIZE} "
                    f"(the footprint of {MAX_LEVELS} levels), got {fs!r}"
                )
            picked = levels_for_filter_size(fs)
            # levels may come along only if it agrees (dataclasses.replace, a to_dict() round trip)
            if self.levels is not None and self.levels != picked:
                raise ConfigError(
                    f"give denoise.levels or denoise.filter_size, not both (got levels={self.levels!r}, "
                    f"filter_size={fs!r}, which picks {picked} levels)"
                )
            # frozen: record the L the filter size picks, so to_dict() tells the levels used
            object.__setattr__(self, "levels", picked)
        elif self.levels is None:
            object.__setattr__(self, "levels", 5)
        else:
            check_levels(self.levels, "denoise.levels")
        if self.backend not in BACKENDS:
            raise ConfigError(f"denoise.backend must be one of {BACKENDS}, got {self.backend!r}")
        for name in PER_LEVEL_FIELDS:
            value = getattr(self, name)
            if isinstance(value, tuple) and len(value) != self.levels:
                raise ConfigError(f"denoise.{name}: a list of per-level values must have one per level "
                                  f"({self.levels}), got {len(value)}")

    @classmethod
    def from_mapping(cls, data: dict[str, Any] | None, where: str = "denoise") -> "DenoiseSettings":
        """Settings from a config mapping (None: the defaults), with strict keys; booleans
        also take yes/no/on/off. A ConfigError names ``where`` and the key."""
        from torchpt.config import coerce_bool

        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a mapping of denoiser settings, got {type(data).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data or {}) - fields)
        if unknown:
            raise ConfigError(f"unknown {where} key(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
        data = dict(data or {})
        for key in ("demodulate_albedo", "use_variance"):
            if key in data:
                data[key] = coerce_bool(data[key], f"{where}.{key}")
        return cls(**data)

    def to_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :func:`atrous` (albedo/variance are passed separately)."""
        kw: dict[str, Any] = {name: _phi_arg(getattr(self, name)) for name in PER_LEVEL_FIELDS}
        kw.update(color_decay=float(self.color_decay), backend=self.backend)
        if self.filter_size is not None:
            kw["filter_size"] = self.filter_size
        else:
            kw["levels"] = self.levels
        return kw

    def to_dict(self) -> dict[str, Any]:
        """The fields as plain values (per-level φ's as lists), as a config file holds them."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def metadata(self, prefix: str = "torchpt:denoise:") -> dict[str, int | float | str]:
        """The fields as image-header attributes (numbers or text; None as "none")."""
        def value(v: Any) -> int | float | str:
            if v is None:
                return "none"
            if isinstance(v, list):
                return ",".join(f"{x:.9g}" for x in v)
            return v if isinstance(v, (int, float, str)) else str(v)

        return {prefix + k: value(v) for k, v in self.to_dict().items()}


# The settings that may hold one value per level.
PER_LEVEL_FIELDS = ("phi_color", "phi_normal", "phi_position", "sigma_luminance")


def _phi_arg(value: float | tuple[float, ...]) -> float | torch.Tensor:
    """A φ as :func:`atrous` takes it: a float, or a (levels,) float64 tensor."""
    return torch.tensor(value, dtype=torch.float64) if isinstance(value, tuple) else float(value)


def _to_bchw(name: str, a, device, h: int | None, w: int | None) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(a) if not isinstance(a, torch.Tensor) else a)
    if t.dim() == 2:
        t = t.unsqueeze(-1)
    if t.dim() != 3:
        raise ShapeError(f"{name}: expected H×W×C, got shape {tuple(t.shape)}")
    if h is not None and (t.shape[0] != h or t.shape[1] != w):
        raise ShapeError(f"{name}: expected H×W×C with H={h}, W={w} (as color), got shape {tuple(t.shape)}")
    if not t.is_floating_point():
        t = t.float()
    return t.to(device).permute(2, 0, 1).unsqueeze(0)


def denoise_image(
    color,
    normal,
    position,
    albedo=None,
    variance=None,
    settings: DenoiseSettings | None = None,
    device: str | torch.device | None = None,
):
    """Denoise one H×W×C image (numpy array or tensor); returns the same kind, H×W×C.

    ``albedo`` is used only if ``settings.demodulate_albedo``; ``variance`` only if
    ``settings.use_variance``.
    """
    settings = settings or DenoiseSettings()
    is_np = not isinstance(color, torch.Tensor)
    if device is None:
        device = color.device if isinstance(color, torch.Tensor) else "cpu"
    c = _to_bchw("color", color, device, None, None)
    h, w = c.shape[-2:]
    n = _to_bchw("normal", normal, device, h, w)
    x = _to_bchw("position", position, device, h, w)
    a = _to_bchw("albedo", albedo, device, h, w) if (albedo is not None and settings.demodulate_albedo) else None
    v = _to_bchw("variance", variance, device, h, w) if (variance is not None and settings.use_variance) else None
    with torch.no_grad():
        out = atrous(c, n, x, albedo=a, variance=v, **settings.to_kwargs())
    out = out[0].permute(1, 2, 0)
    return out.cpu().numpy() if is_np else out
