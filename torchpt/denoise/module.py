"""The À-Trous denoiser as an ``nn.Module`` whose φ's are learnable (stored in log space)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import nn

from torchpt.denoise.functional import atrous, check_call
from torchpt.denoise.params import FEATURES, PHI_MAX, PHI_MIN, check_positive, resolve_levels
from torchpt.denoise.settings import PER_LEVEL_FIELDS, DenoiseSettings
from torchpt.errors import ConfigError

if TYPE_CHECKING:
    from torchpt.denoise.graph import AtrousGraph
    from torchpt.denoise.learned import LearnedATrous

__all__ = ["ATrous"]

_LOG_PHI_MIN = math.log(PHI_MIN)
_LOG_PHI_MAX = math.log(PHI_MAX)


class ATrous(nn.Module):
    """Edge-avoiding À-Trous wavelet denoiser; see :func:`torchpt.denoise.atrous`.

    The Module holds only parameters: ``log_phi_color``, ``log_phi_normal``,
    ``log_phi_position`` and ``log_sigma_luminance``, each of shape (1,) or, with
    ``per_level=True``, (L,). Log space keeps every φ positive under any optimiser step.

    Args:
        levels / filter_size: as in :func:`atrous` (at most
            :data:`~torchpt.denoise.params.MAX_LEVELS` = 16 levels, filter_size at most 262141).
        settings: where every option left None comes from (default:
            :class:`DenoiseSettings`' defaults), as for :func:`atrous`.
        features: "normalized" | "raw" (see :func:`atrous`).
        phi_color, phi_normal, phi_position, sigma_luminance: initial values (finite, > 0);
            with ``per_level``, also a sequence of one value per level.
            In the filter each φ is clamped to [PHI_MIN, PHI_MAX] = [1e-20, 1e20], so an
            optimiser driving a log-φ far out cannot produce inf/0 scales (the gradient
            is then 0, as for any clamp).
        color_decay: φ_c,i = φ_c,i⁽⁰⁾ · color_decay^i (a fixed hyper-parameter, not learned;
            finite, > 0).
        per_level: one φ set per level.
        learnable: if False the φ's are buffers-like parameters with requires_grad=False.
        albedo_eps, backend: as in :func:`atrous`.

    Shapes in ``forward``: color B×C×H×W, normal B×Gn×H×W, position B×Gx×H×W,
    albedo B×{1,C}×H×W, variance B×{1,C}×H×W → B×C×H×W in ``color``'s dtype.
    """

    def __init__(
        self,
        levels: int | None = None,
        filter_size: int | None = None,
        *,
        settings: DenoiseSettings | None = None,
        features: str | None = None,
        phi_color: float | Sequence[float] | None = None,
        phi_normal: float | Sequence[float] | None = None,
        phi_position: float | Sequence[float] | None = None,
        color_decay: float | None = None,
        sigma_luminance: float | Sequence[float] | None = None,
        per_level: bool = False,
        learnable: bool = True,
        albedo_eps: float | None = None,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        base = settings if settings is not None else DenoiseSettings()
        if features is not None and features != base.features:
            if features not in FEATURES:
                raise ConfigError(f"features must be one of {FEATURES}, got {features!r}")
            base = dataclasses.replace(base, features=features)
        if levels is not None and filter_size is not None:
            raise ConfigError("pass either levels or filter_size, not both")
        self.levels = base.levels if levels is None and filter_size is None else resolve_levels(levels, filter_size)
        self.features = base.features
        self.color_decay = check_positive("color_decay", base.color_decay if color_decay is None else color_decay)
        self.albedo_eps = check_positive("albedo_eps", base.albedo_eps if albedo_eps is None else albedo_eps)
        self.backend = base.backend if backend is None else backend
        n = self.levels if per_level else 1
        given = {"phi_color": phi_color, "phi_normal": phi_normal, "phi_position": phi_position,
                 "sigma_luminance": sigma_luminance}
        for name in PER_LEVEL_FIELDS:
            value = base.phi(name) if given[name] is None else given[name]
            if isinstance(value, (list, tuple)):
                if not per_level or len(value) != self.levels:
                    raise ConfigError(f"{name}: a sequence gives one value per level, so it needs per_level=True "
                                      f"and {self.levels} values; got {len(value)} with per_level={per_level}")
                init = torch.tensor([math.log(check_positive(f"{name}[{i}]", v)) for i, v in enumerate(value)])
            else:
                init = torch.full((max(n, 1),), math.log(check_positive(name, value)))
            self.register_parameter("log_" + name, nn.Parameter(init, requires_grad=learnable))
        self.per_level = per_level

    @classmethod
    def from_settings(cls, settings: DenoiseSettings, *, per_level: bool | None = None,
                      learnable: bool = True) -> "ATrous":
        """A Module that starts from ``settings`` (a scalar φ is repeated per level with
        ``per_level``; per-level φ's need it). ``per_level`` None: per level if
        ``settings`` hold any per-level list."""
        if per_level is None:
            per_level = any(isinstance(getattr(settings, k), tuple) for k in PER_LEVEL_FIELDS)
        phis = {}
        for name in PER_LEVEL_FIELDS:
            v = settings.phi(name)
            phis[name] = (list(v) if isinstance(v, tuple) else [v] * settings.levels) if per_level else v
        return cls(settings=settings, per_level=per_level, learnable=learnable, **phis)

    @staticmethod
    def pretrained(map_location: str | torch.device = "cpu") -> "LearnedATrous":
        """The learned À-Trous: this filter with per-pixel φ's and a per-pixel blend of
        its levels predicted by the shipped network (:class:`~torchpt.denoise.LearnedATrous`,
        ``model: learned`` in :class:`DenoiseSettings`)."""
        from torchpt.denoise.learned import LearnedATrous

        return LearnedATrous.pretrained(map_location)

    def to_settings(self, base: DenoiseSettings | None = None) -> DenoiseSettings:
        """``base`` (default: :class:`DenoiseSettings`' defaults) with this Module's levels,
        colour decay and current φ's (per-level ones as tuples), for a config file or
        :func:`~torchpt.denoise.denoise_image`."""
        values: dict[str, float | tuple[float, ...]] = {}
        for name, t in self.phis().items():
            v = [float(x) for x in t.detach().cpu().double()]
            values[name] = tuple(v) if self.per_level else v[0]
        return dataclasses.replace(base or DenoiseSettings(), levels=self.levels, filter_size=None,
                                   features=self.features, color_decay=self.color_decay,
                                   albedo_eps=self.albedo_eps, **values)

    def phis(self) -> dict[str, torch.Tensor]:
        """Current φ's (positive, in [PHI_MIN, PHI_MAX]), each of shape (1,) or (L,).

        The clamp is taken on the log: exp of a far-out log-φ would be 0 or inf in float32
        and its gradient 0·inf = NaN; clamped, the gradient there is just 0.
        """

        def phi(log_phi: torch.Tensor) -> torch.Tensor:
            return log_phi.clamp(_LOG_PHI_MIN, _LOG_PHI_MAX).exp()

        return {
            "phi_color": phi(self.log_phi_color),
            "phi_normal": phi(self.log_phi_normal),
            "phi_position": phi(self.log_phi_position),
            "sigma_luminance": phi(self.log_sigma_luminance),
        }

    def forward(
        self,
        color: torch.Tensor,
        normal: torch.Tensor,
        position: torch.Tensor,
        albedo: torch.Tensor | None = None,
        variance: torch.Tensor | None = None,
    ) -> torch.Tensor:
        return atrous(
            color,
            normal,
            position,
            albedo=albedo,
            variance=variance,
            levels=self.levels,
            features=self.features,
            color_decay=self.color_decay,
            albedo_eps=self.albedo_eps,
            backend=self.backend,
            **self.phis(),
        )

    def graph(
        self,
        color: torch.Tensor,
        normal: torch.Tensor,
        position: torch.Tensor,
        albedo: torch.Tensor | None = None,
        *,
        return_levels: bool = False,
    ) -> "AtrousGraph":
        """This Module's filter on these CUDA tensors, captured as a CUDA graph (see
        :func:`~torchpt.denoise.atrous_graph`). The φ's are read from the parameters at
        every replay, so the graph follows an optimiser; there is no gradient through it."""
        from torchpt.denoise.graph import capture, check_fused

        if self.features != "raw":
            raise ConfigError("ATrous.graph captures the raw formula only: build the Module with features='raw'")
        levels, _ = check_call(color, normal, position, albedo, None, self.levels, None, self.color_decay)
        phis = self.phis()
        check_fused(color, normal, position, albedo, levels,
                    {k: phis[k] for k in ("phi_color", "phi_normal", "phi_position")})

        def current():
            p = self.phis()
            return p["phi_color"], p["phi_normal"], p["phi_position"]

        return capture(color, normal, position, albedo, current, levels, self.color_decay, self.albedo_eps,
                       return_levels)

    def extra_repr(self) -> str:
        return f"levels={self.levels}, features={self.features!r}, color_decay={self.color_decay}, backend={self.backend!r}"
