"""Smooth dielectric: Snell refraction, Fresnel reflection, total internal reflection.

The local +z is the outward normal, so ``wi.z > 0`` means the ray arrives from the
outside (entering). ``ior`` is the inside's index; the outside is 1.
"""

from __future__ import annotations

import torch

from torchpt.rays import rows

from torchpt.materials.base import BSDF, BSDFSample, reflect_local
from torchpt.materials.fresnel import fresnel_dielectric, fresnel_schlick
from torchpt.materials.registry import DIELECTRIC


def dielectric_sample(tint: torch.Tensor, ior: torch.Tensor, schlick: torch.Tensor, wi: torch.Tensor,
                      u_lobe: torch.Tensor) -> BSDFSample:
    """Choose reflection with probability F, else refraction; weight = tint (F cancels).

    Refracted radiance is scaled by (eta_i / eta_t)^2, the solid-angle compression
    at the interface (radiance transport, as in Mitsuba and pbrt).
    """
    cos_i = wi[:, 2]
    entering = cos_i > 0
    eta = torch.where(entering, ior, 1.0 / ior)  # n_t / n_i
    f_exact, cos_t = fresnel_dielectric(cos_i.abs(), eta)
    f_schlick, _ = fresnel_schlick(cos_i.abs(), eta)
    F = torch.where(schlick > 0, f_schlick, f_exact)
    reflect = u_lobe < F
    sign = torch.where(entering, 1.0, -1.0).to(wi.dtype)
    # wt = -wi / eta + (cos_i / eta - cos_t) n, with n on the side of wi.
    wt = -wi / eta[:, None]
    wt = torch.cat([wt[:, :2], (-sign * cos_t)[:, None]], dim=-1)
    wt = wt / wt.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    wo = torch.where(reflect[:, None], reflect_local(wi), wt)
    scale = torch.where(reflect, 1.0, 1.0 / (eta * eta))
    ones = torch.ones_like(cos_i)
    return BSDFSample(wo=wo, weight=tint * scale[:, None], pdf=ones, delta=ones > 0)


class Dielectric(BSDF):
    name, kind = DIELECTRIC.name, DIELECTRIC.kind
    has_delta, has_smooth = True, False

    def sample(self, mat, mid, wi, u):
        return dielectric_sample(rows(mat.specular_color, mid), rows(mat.ior, mid), rows(mat.schlick, mid), wi, u[:, 0])

    def albedo(self, mat, mid):
        return rows(mat.specular_color, mid)
