"""The denoiser's one settings schema, :class:`DenoiseSettings`.

Every route to the filter reads it: :func:`~torchpt.denoise.atrous` and
:class:`~torchpt.denoise.ATrous` take their defaults from it, and ``torchpt render
--denoise``, ``torchpt denoise``, ``torchpt bench`` (``denoise:``) and ``torchpt
train-denoiser`` all build one from their config and call
:func:`~torchpt.denoise.denoise_image` (or, to learn, the Module built from it).
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from typing import Any

from torchpt.denoise.features import NORMALIZED_DEFAULTS
from torchpt.denoise.params import (
    BACKENDS,
    DEFAULT_PHI_COLOR,
    DEFAULT_PHI_NORMAL,
    DEFAULT_PHI_POSITION,
    DEFAULT_SIGMA_LUMINANCE,
    FEATURES,
    check_levels,
    check_positive,
    resolve_levels,
)
from torchpt.errors import ConfigError

__all__ = ["DenoiseSettings", "MODELS", "PER_LEVEL_FIELDS", "RAW_DEFAULTS"]

#: What ``model`` may name: the filter with its φ's, or with per-pixel φ's from the network.
MODELS = ("atrous", "learned")
# The settings that may hold one value per level.
PER_LEVEL_FIELDS = ("phi_color", "phi_normal", "phi_position", "sigma_luminance")
#: φ defaults of ``features="raw"`` (the original formula, φ's in the inputs' units).
RAW_DEFAULTS = {"phi_color": DEFAULT_PHI_COLOR, "phi_normal": DEFAULT_PHI_NORMAL,
                "phi_position": DEFAULT_PHI_POSITION, "sigma_luminance": DEFAULT_SIGMA_LUMINANCE}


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
        features: "normalized" (default): scale-free distances (positions in units of the
            image's pixel footprint, colour relative to the image's mean luminance,
            background pixels kept apart, specular pixels left undemodulated, fireflies
            clamped; see :mod:`torchpt.denoise.features`), so one set of φ's fits any
            scene scale and exposure. "raw": the original formula, φ's in the units of
            the inputs.
        phi_color: φ_c, colour edge-stopping (squared colour distance). None: the default
            of ``features`` (raw: 4.0, squared linear colour).
        phi_normal: φ_n, normal edge-stopping (squared unit-normal distance / s²). None:
            the default of ``features`` (raw: 0.1).
        phi_position: φ_x, position edge-stopping. None: the default of ``features``
            (raw: 0.1 squared world units, which suits a ~10-unit scene only).
            Each φ (and ``sigma_luminance``) is one number, or a list of ``levels``
            numbers, one per level (what ``torchpt train-denoiser`` learns with
            ``per_level``); lists are stored as tuples.
        color_decay: φ_c,i = φ_c · color_decay^i. Default 0.5.
            The φ's, color_decay and sigma_luminance must be finite and > 0; the filter
            clamps each φ (φ_c,i after the decay) to [1e-20, 1e20] (see
            :data:`~torchpt.denoise.params.PHI_MIN`), where its weights are already 0 or 1.
        demodulate_albedo: filter colour / albedo and multiply back when an albedo is
            given. Default True (it keeps texture detail; see docs/denoiser.md).
        use_variance: use the SVGF variance-guided colour weight when a variance is given.
        sigma_luminance: σ_l of that weight. None: the default (4).
        albedo_eps: ε of the demodulation c / max(albedo, ε). Default 1e-3.
        backend: 'auto' | 'torch' | 'triton' (see :func:`~torchpt.denoise.atrous`).
        model: 'atrous' (default: the filter with the φ's above) or 'learned': the same
            filter with per-pixel φ's and level blend predicted by a small network
            (:class:`~torchpt.denoise.LearnedATrous`; it always runs the normalized
            features with its own backend "auto", the fused kernels on CUDA, and uses
            ``levels`` and the switches of the weights file and these settings'
            ``demodulate_albedo``; the φ's, ``features``, ``color_decay``,
            ``use_variance`` and ``backend`` are not used).
        weights: the learned model's weights file (None: the shipped weights,
            :data:`~torchpt.denoise.learned.PRETRAINED`). Only with ``model: learned``.
    """

    levels: int | None = None
    filter_size: int | None = None
    features: str = "normalized"
    phi_color: float | tuple[float, ...] | None = None
    phi_normal: float | tuple[float, ...] | None = None
    phi_position: float | tuple[float, ...] | None = None
    color_decay: float = 0.5
    demodulate_albedo: bool = True
    use_variance: bool = False
    sigma_luminance: float | tuple[float, ...] | None = None
    albedo_eps: float = 1e-3
    backend: str = "auto"
    model: str = "atrous"
    weights: str | None = None

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ConfigError(f"denoise.model must be one of {MODELS}, got {self.model!r}")
        if self.weights is not None and (self.model != "learned" or not isinstance(self.weights, str)
                                         or not self.weights):
            raise ConfigError(f"denoise.weights: a weights file name, only with model: learned; got "
                              f"{self.weights!r} with model {self.model!r}")
        if self.features not in FEATURES:
            raise ConfigError(f"denoise.features must be one of {FEATURES}, got {self.features!r}")
        check_positive("denoise.color_decay", self.color_decay)
        check_positive("denoise.albedo_eps", self.albedo_eps)
        for name in PER_LEVEL_FIELDS:
            value = getattr(self, name)
            if isinstance(value, (list, tuple)):
                # frozen: a tuple keeps the settings hashable and comparable
                object.__setattr__(self, name, tuple(check_positive(f"denoise.{name}[{i}]", v)
                                                     for i, v in enumerate(value)))
            elif value is not None:
                check_positive(f"denoise.{name}", value)
        for name in ("demodulate_albedo", "use_variance"):
            # Any other value would be read by its truth: the string "no" would switch it on.
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"denoise.{name} must be true or false, got {getattr(self, name)!r}")
        if self.filter_size is None and self.levels is not None:
            check_levels(self.levels, "denoise.levels")
        # frozen: record the L used, so that to_dict() tells it
        object.__setattr__(self, "levels", resolve_levels(self.levels, self.filter_size, "denoise."))
        if self.backend not in BACKENDS:
            raise ConfigError(f"denoise.backend must be one of {BACKENDS}, got {self.backend!r}")
        for name in PER_LEVEL_FIELDS:
            value = getattr(self, name)
            if isinstance(value, tuple) and len(value) != self.levels:
                raise ConfigError(f"denoise.{name}: a list of per-level values must have one per level "
                                  f"({self.levels}), got {len(value)}")

    def phi(self, name: str) -> float | tuple[float, ...]:
        """The value of φ field ``name`` the filter uses: the field, or if it is None the
        default of :attr:`features`."""
        value = getattr(self, name)
        if value is not None:
            return value
        return (NORMALIZED_DEFAULTS if self.features == "normalized" else RAW_DEFAULTS)[name]

    def resolved(self) -> "DenoiseSettings":
        """These settings with every φ filled in (:meth:`phi`)."""
        return dataclasses.replace(self, **{k: self.phi(k) for k in PER_LEVEL_FIELDS})

    def inputs(self, albedo: Any = None, variance: Any = None) -> tuple[Any, Any]:
        """The (albedo, variance) the filter reads: each as given, or None when its switch
        (``demodulate_albedo``, ``use_variance``) is off. Every route to the filter applies
        this one rule."""
        return (albedo if self.demodulate_albedo else None), (variance if self.use_variance else None)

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

    def to_dict(self) -> dict[str, Any]:
        """The fields as plain values (per-level φ's as lists), as a config file holds them."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    def metadata(self, prefix: str = "torchpt:denoise:") -> dict[str, int | float | str]:
        """The fields as image-header attributes (numbers or text; None as "none"), with
        the φ's the filter used."""
        def value(v: Any) -> int | float | str:
            if v is None:
                return "none"
            if isinstance(v, list):
                return ",".join(f"{x:.9g}" for x in v)
            return v if isinstance(v, (int, float, str)) else str(v)

        return {prefix + k: value(v) for k, v in self.resolved().to_dict().items()}
