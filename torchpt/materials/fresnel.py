"""Fresnel terms and refraction for smooth dielectrics."""

from __future__ import annotations

import torch

from torchpt.vector import sqrt_clamped


def fresnel_dielectric(cos_i: torch.Tensor, eta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact unpolarised Fresnel reflectance.

    ``cos_i`` (N,) > 0: cosine of the incident angle on the incident side; ``eta``
    (N,) = n_transmitted / n_incident. Returns (F, cos_t) with F = 1 and cos_t = 0
    under total internal reflection.
    """
    cos_i = cos_i.clamp(0.0, 1.0)
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    tir = sin2_t >= 1.0
    # Total internal reflection's rows are replaced below: their zero gradient must not
    # meet √'s infinite derivative at 0.
    cos_t = sqrt_clamped(1.0 - sin2_t)
    r_s = (cos_i - eta * cos_t) / (cos_i + eta * cos_t).clamp_min(1e-30)
    r_p = (eta * cos_i - cos_t) / (eta * cos_i + cos_t).clamp_min(1e-30)
    f = 0.5 * (r_s * r_s + r_p * r_p)
    return torch.where(tir, 1.0, f.clamp(0.0, 1.0)), torch.where(tir, 0.0, cos_t)


def fresnel_schlick(cos_i: torch.Tensor, eta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Schlick's approximation (the original tracer's choice), with exact TIR.

    Uses the cosine on the optically thinner side, so it is right when leaving glass.
    Same arguments and returns as :func:`fresnel_dielectric`.
    """
    cos_i = cos_i.clamp(0.0, 1.0)
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    tir = sin2_t >= 1.0
    cos_t = sqrt_clamped(1.0 - sin2_t)
    r0 = ((eta - 1.0) / (eta + 1.0)) ** 2
    c = torch.where(eta >= 1.0, cos_i, cos_t)
    f = r0 + (1.0 - r0) * (1.0 - c) ** 5
    return torch.where(tir, 1.0, f), torch.where(tir, 0.0, cos_t)
