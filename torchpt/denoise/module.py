"""The À-Trous denoiser as an ``nn.Module`` whose φ's are learnable (stored in log space)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import nn

from torchpt.denoise.functional import (
    DEFAULT_PHI_COLOR,
    DEFAULT_PHI_NORMAL,
    DEFAULT_PHI_POSITION,
    DEFAULT_SIGMA_LUMINANCE,
    PHI_MAX,
    PHI_MIN,
    atrous,
    check_call,
    check_levels,
    check_positive,
    levels_for_filter_size,
)
from torchpt.denoise.settings import PER_LEVEL_FIELDS, DenoiseSettings
from torchpt.errors import ConfigError

if TYPE_CHECKING:
    from torchpt.denoise.graph import AtrousGraph

__all__ = ["ATrous"]

_LOG_PHI_MIN = math.log(PHI_MIN)
_LOG_PHI_MAX = math.log(PHI_MAX)


class ATrous(nn.Module):
    """Edge-avoiding À-Trous wavelet denoiser; see :func:`torchpt.denoise.atrous`.

    The Module holds only parameters: ``log_phi_color``, ``log_phi_normal``,
    ``log_phi_position`` and ``log_sigma_luminance``, each of shape (1,) or, with
    ``per_level=True``, (L,). Log space keeps every φ positive under any optimiser step.

    Args:
        levels / filter_size: as in :func:`atrous` (default 5 levels; at most
            :data:`~torchpt.denoise.functional.MAX_LEVELS` = 16 levels, filter_size at most 262141).
        phi_color, phi_normal, phi_position, sigma_luminance: initial values (finite, > 0);
            with ``per_level``, also a sequence of one value per level.
            In the filter each φ is clamped to [PHI_MIN, PHI_MAX] = [1e-20, 1e20], so an
            optimiser driving a log-φ far out cannot produce inf/0 scales (the gradient
            is then 0, as for any clamp).
        color_decay: φ_c,i = φ_c,i⁽⁰⁾ · color_decay^i (a fixed hyper-parameter, not learned;
            finite, > 0).
        per_level: one φ set per level.
        learnable: if False the φ's are buffers-like parameters with requires_grad=False.
        backend: 'auto' | 'torch' | 'triton' (see :func:`atrous`).

    Shapes in ``forward``: color B×C×H×W, normal B×Gn×H×W, position B×Gx×H×W,
    albedo B×{1,C}×H×W, variance B×{1,C}×H×W → B×C×H×W in ``color``'s dtype.
    """

    def __init__(
        self,
        levels: int | None = None,
        filter_size: int | None = None,
        *,
        phi_color: float | Sequence[float] = DEFAULT_PHI_COLOR,
        phi_normal: float | Sequence[float] = DEFAULT_PHI_NORMAL,
        phi_position: float | Sequence[float] = DEFAULT_PHI_POSITION,
        color_decay: float = 0.5,
        sigma_luminance: float | Sequence[float] = DEFAULT_SIGMA_LUMINANCE,
        per_level: bool = False,
        learnable: bool = True,
        albedo_eps: float = 1e-3,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        if levels is not None and filter_size is not None:
            raise ConfigError("pass either levels or filter_size, not both")
        if filter_size is not None:
            levels = levels_for_filter_size(filter_size)
        self.levels = check_levels(5 if levels is None else levels)
        self.color_decay = check_positive("color_decay", color_decay)
        self.albedo_eps = float(albedo_eps)
        self.backend = backend
        n = self.levels if per_level else 1
        for name, value in (
            ("phi_color", phi_color),
            ("phi_normal", phi_normal),
            ("phi_position", phi_position),
            ("sigma_luminance", sigma_luminance),
        ):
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
        """A Module that starts from ``settings``' levels, φ's and colour decay (a scalar φ
        is repeated per level with ``per_level``; per-level φ's need it). ``per_level``
        None: per level if ``settings`` hold any per-level list."""
        if per_level is None:
            per_level = any(isinstance(getattr(settings, k), tuple) for k in PER_LEVEL_FIELDS)
        phis = {}
        for name in PER_LEVEL_FIELDS:
            v = getattr(settings, name)
            phis[name] = (list(v) if isinstance(v, tuple) else [v] * settings.levels) if per_level else v
        return cls(settings.levels, color_decay=settings.color_decay, per_level=per_level, learnable=learnable,
                   backend=settings.backend, **phis)

    def to_settings(self, base: DenoiseSettings | None = None) -> DenoiseSettings:
        """``base`` (default: :class:`DenoiseSettings`' defaults) with this Module's levels,
        colour decay and current φ's (per-level ones as tuples), for a config file or
        :func:`~torchpt.denoise.denoise_image`."""
        values: dict[str, float | tuple[float, ...]] = {}
        for name, t in self.phis().items():
            v = [float(x) for x in t.detach().cpu().double()]
            values[name] = tuple(v) if self.per_level else v[0]
        return dataclasses.replace(base or DenoiseSettings(), levels=self.levels, filter_size=None,
                                   color_decay=self.color_decay, **values)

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
        return f"levels={self.levels}, color_decay={self.color_decay}, backend={self.backend!r}"
