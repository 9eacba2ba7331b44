"""The glTF 2.0 metallic-roughness BSDF (``pbr``), two-sided.

    f = f_spec + f_diff
    f_spec = F(wi.h) D(h) G2(wi, wo) / (4 |cos_i| |cos_o|)        GGX, alpha = roughness^2
    F      = F0 + (1 - F0) (1 - wi.h)^5                           Schlick
    F0     = lerp(0.04, base_color, metallic)
    f_diff = (1 - metallic) base_color / pi
             * (1 - E(cos_i)) (1 - E(cos_o)) / (1 - E_avg)

E is the directional albedo of the dielectric (F0 = 0.04) specular lobe and E_avg its
cosine-weighted average (``ggx.specular_albedo``). The diffuse lobe then reflects
exactly base_color (1 - E(cos_i)) of the light, so the total albedo
E_spec + (1 - metallic) base (1 - E) never exceeds 1, and f stays reciprocal (the
scaling is symmetric in wi and wo). This is the energy-preserving diffuse of Kulla &
Conty ("Revisiting Physically Based Shading at Imageworks", 2017) in place of glTF's
non-reciprocal ``(1 - F(v.h))`` mix. The rough metal lobe loses the energy of
multiple scattering between microfacets, as single-scattering GGX does.

Sampling: the specular lobe by visible normals (Heitz 2018), the diffuse lobe by the
cosine, chosen with a probability from their estimated albedos for wi; ``pdf`` is
the mixture density and the sample weight is eval / pdf.

Shading below the surface (wi.z < 0, a back face) is mirrored onto the upper side.
"""

from __future__ import annotations

import math

import torch

from torchpt.materials.base import BSDF, BSDFSample
from torchpt.materials.ggx import (ALPHA_MIN, ggx_d, half_vector, reflect, sample_vndf, schlick_weight,
                                   smith_g2, specular_albedo, specular_albedo_avg, vndf_reflect_pdf)
from torchpt.materials.registry import PBR as PBR_TYPE
from torchpt.sampling import cosine_hemisphere
from torchpt.vector import dot

DIELECTRIC_F0 = 0.04


def _lum(c: torch.Tensor) -> torch.Tensor:
    return 0.2126 * c[:, 0] + 0.7152 * c[:, 1] + 0.0722 * c[:, 2]


def _upper(wi: torch.Tensor, wo: torch.Tensor | None = None):
    """Mirror (wi, wo) so that wi.z >= 0; returns the flipped vectors and the sign."""
    sign = torch.where(wi[:, 2] < 0, -1.0, 1.0).to(wi.dtype)
    f = torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], -1)
    return wi * f, (None if wo is None else wo * f), f


class PBRParams:
    """Per-ray parameters (N, ...) of the pbr model, gathered once."""

    def __init__(self, base: torch.Tensor, metallic: torch.Tensor, roughness: torch.Tensor) -> None:
        self.base = base
        self.metallic = metallic.clamp(0, 1)
        self.roughness = roughness.clamp(0, 1)
        self.alpha = (self.roughness * self.roughness).clamp_min(ALPHA_MIN)
        m = self.metallic[:, None]
        self.f0 = DIELECTRIC_F0 * (1 - m) + base * m
        self.diffuse = base * (1 - m)

    @classmethod
    def gather(cls, mat, mid) -> "PBRParams":
        return cls(mat.base_color[mid], mat.metallic[mid], mat.roughness[mid])

    def detached(self) -> "PBRParams":
        """The same parameters cut from autograd: what sampling uses (see :func:`pbr_sample`)."""
        if not (self.base.requires_grad or self.metallic.requires_grad or self.roughness.requires_grad):
            return self
        return PBRParams(self.base.detach(), self.metallic.detach(), self.roughness.detach())


def pbr_eval(p: PBRParams, wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
    """f(wi, wo) |cos_o| (N, 3)."""
    wi, wo, _ = _upper(wi, wo)
    ok = (wo[:, 2] > 0) & (wi[:, 2] > 0)
    mu_i, mu_o = wi[:, 2].clamp(1e-6, 1), wo[:, 2].clamp(1e-6, 1)
    h = half_vector(wi, wo)
    w = schlick_weight(dot(wi, h))[:, None]
    F = p.f0 + (1 - p.f0) * w
    spec = F * (ggx_d(h, p.alpha) * smith_g2(wi, wo, p.alpha) / (4 * mu_i))[:, None]
    e_i = specular_albedo(mu_i, p.roughness, DIELECTRIC_F0)
    e_o = specular_albedo(mu_o, p.roughness, DIELECTRIC_F0)
    e_avg = specular_albedo_avg(p.roughness, DIELECTRIC_F0)
    scale = ((1 - e_i).clamp_min(0) * (1 - e_o).clamp_min(0) / (1 - e_avg).clamp_min(1e-6))
    diff = p.diffuse * (scale * mu_o / math.pi)[:, None]
    return torch.where(ok[:, None], spec + diff, 0.0)


def _p_spec(p: PBRParams, wi_up: torch.Tensor) -> torch.Tensor:
    mu = wi_up[:, 2].clamp(1e-6, 1)
    e_s = specular_albedo(mu, p.roughness, _lum(p.f0))
    e_d = _lum(p.diffuse) * (1 - specular_albedo(mu, p.roughness, DIELECTRIC_F0)).clamp_min(0)
    return (e_s / (e_s + e_d).clamp_min(1e-12)).clamp(0, 1)


def pbr_pdf(p: PBRParams, wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
    wi, wo, _ = _upper(wi, wo)
    ok = (wo[:, 2] > 0) & (wi[:, 2] > 0)
    ps = _p_spec(p, wi)
    h = half_vector(wi, wo)
    pdf = ps * vndf_reflect_pdf(wi, h, p.alpha) + (1 - ps) * wo[:, 2].clamp_min(0) / math.pi
    return torch.where(ok, pdf, 0.0)


def pbr_sample(p: PBRParams, wi: torch.Tensor, u: torch.Tensor) -> BSDFSample:
    """u (N, 3): lobe choice, then two for the direction.

    Detached sampling (as Mitsuba 3 differentiates BSDF parameters): the direction and
    its pdf come from the parameters cut from autograd, and only f carries gradients,
    so the weight's derivative is ∂f/∂θ / pdf, whose mean is the derivative of the
    reflected radiance. Differentiating f / pdf with the direction moving along would
    need the derivative of everything the moved ray sees, hit points and visibility
    included, which the tracer does not provide. Values are the same either way.
    """
    pd = p.detached()
    wi_up, _, flip = _upper(wi)
    ps = _p_spec(pd, wi_up)
    h = sample_vndf(wi_up, pd.alpha, u[:, 1:3])
    wo_s = reflect(wi_up, h)
    wo_d = cosine_hemisphere(u[:, 1:3])
    wo_up = torch.where((u[:, 0] < ps)[:, None], wo_s, wo_d)
    wo = wo_up * flip
    pdf = pbr_pdf(pd, wi, wo)
    f = pbr_eval(p, wi, wo)
    ok = pdf > 1e-12
    weight = torch.where(ok[:, None], f / pdf.clamp_min(1e-12)[:, None], 0.0)
    return BSDFSample(wo=wo, weight=weight, pdf=torch.where(ok, pdf, 0.0),
                      delta=torch.zeros_like(ok))


class PBR(BSDF):
    name, kind = PBR_TYPE.name, PBR_TYPE.kind
    has_delta, has_smooth = False, True

    def sample(self, mat, mid, wi, u):
        return pbr_sample(PBRParams.gather(mat, mid), wi, u)

    def eval(self, mat, mid, wi, wo):
        return pbr_eval(PBRParams.gather(mat, mid), wi, wo)

    def pdf(self, mat, mid, wi, wo):
        return pbr_pdf(PBRParams.gather(mat, mid), wi, wo)
