"""Rough dielectric (``rough_dielectric``): GGX microfacet reflection and refraction.

Walter, Marschner, Li & Torrance 2007, "Microfacet Models for Refraction through Rough
Surfaces", with visible-normal sampling (Heitz 2018) and the height-correlated Smith
G2, written after pbrt-v4's ``DielectricBxDF``. Local +z is the outward normal; the
inside has index ``ior`` (the outside 1). A microfacet normal h is sampled from the
visible normals of wi; the path reflects with probability F(wi.h) (exact Fresnel) and
refracts otherwise, so the pdf is the VNDF pdf times F or 1 - F, times the Jacobian
of reflection or refraction. Refracted radiance is scaled by 1 / eta^2 like the smooth
dielectric (radiance transport). Tinted by ``color``. Roughness 0 is clamped to
alpha = 1e-3 (use ``dielectric`` for perfectly smooth glass).
"""

from __future__ import annotations

import torch

from torchpt.materials.base import BSDF, BSDFSample
from torchpt.materials.fresnel import fresnel_dielectric
from torchpt.materials.ggx import ALPHA_MIN, ggx_d, reflect, sample_vndf, smith_g1, smith_g2
from torchpt.materials.registry import ROUGH_DIELECTRIC
from torchpt.vector import dot


def _flip(wi, wo, ior):
    """Work with wi on the +z side: returns flipped wi, wo and the relative eta = n_t / n_i."""
    s = torch.where(wi[:, 2] < 0, -1.0, 1.0).to(wi.dtype)
    f = torch.stack([torch.ones_like(s), torch.ones_like(s), s], -1)
    eta = torch.where(s > 0, ior, 1.0 / ior)
    return wi * f, (None if wo is None else wo * f), f, eta


def _vndf_h_pdf(w, h, alpha):
    return smith_g1(w, alpha) * dot(w, h).clamp_min(0) * ggx_d(h, alpha) / w[:, 2].clamp_min(1e-12)


def rough_dielectric_eval_pdf(tint, ior, alpha, wi, wo):
    """(f |cos_o| (N, 3), pdf (N,)) for directions in the local frame."""
    wi, wo, _, eta = _flip(wi, wo, ior)
    cos_i, cos_o = wi[:, 2], wo[:, 2]
    is_r = cos_o > 0
    etap = torch.where(is_r, 1.0, eta)
    wm = wi + wo * etap[:, None]
    wm = wm * torch.where(wm[:, 2] < 0, -1.0, 1.0).to(wm.dtype)[:, None]
    ok = (wm.norm(dim=-1) > 1e-9) & (cos_o != 0) & (cos_i > 0)
    wm = wm / wm.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    d_i, d_o = dot(wi, wm), dot(wo, wm)
    ok = ok & (d_i > 0) & (d_o * cos_o > 0)  # no back-facing microfacets
    F, _ = fresnel_dielectric(d_i.clamp(0, 1), eta)
    D = ggx_d(wm, alpha)
    G = smith_g2(wi, wo, alpha)
    p_h = _vndf_h_pdf(wi, wm, alpha)
    # reflection
    f_r = F * D * G / (4 * cos_i.clamp_min(1e-12))
    pdf_r = p_h / (4 * d_i.clamp_min(1e-12)) * F
    # transmission
    denom = (d_o + d_i / eta) ** 2  # (wo.wm + wi.wm / eta)^2 with wo inside
    f_t = (1 - F) * D * G * (d_i * d_o).abs() / (cos_i.clamp_min(1e-12) * denom.clamp_min(1e-20)) / (eta * eta)
    pdf_t = p_h * d_o.abs() / denom.clamp_min(1e-20) * (1 - F)
    f = torch.where(is_r, f_r, f_t)
    pdf = torch.where(is_r, pdf_r, pdf_t)
    f = torch.where(ok, f, 0.0)
    pdf = torch.where(ok, pdf, 0.0)
    return tint * f[:, None], pdf


def rough_dielectric_sample(tint, ior, alpha, wi, u) -> BSDFSample:
    """Detached sampling, as in :func:`~torchpt.materials.pbr.pbr_sample`: the direction
    and pdf come from the parameters cut from autograd; only f carries gradients."""
    grad = ior.requires_grad or alpha.requires_grad  # the tint does not steer sampling
    ior_s, alpha_s = (ior.detach(), alpha.detach()) if grad else (ior, alpha)
    wi_u, _, flip, eta = _flip(wi, None, ior_s)
    h = sample_vndf(wi_u, alpha_s, u[:, 1:3])
    c = dot(wi_u, h).clamp(0, 1)
    F, cos_t = fresnel_dielectric(c, eta)
    r = reflect(wi_u, h)
    t = -wi_u / eta[:, None] + (c / eta - cos_t)[:, None] * h
    t = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    is_r = u[:, 0] < F
    wo_u = torch.where(is_r[:, None], r, t)
    wo = wo_u * flip
    f, pdf = rough_dielectric_eval_pdf(tint, ior, alpha, wi, wo)
    if grad:
        pdf = rough_dielectric_eval_pdf(tint, ior_s, alpha_s, wi, wo)[1].detach()
    # A reflection that ends below, or a refraction that ends above, is a failed sample
    # (as in pbrt): evaluating it would credit the other lobe's density.
    ok = (pdf > 1e-12) & torch.where(is_r, wo_u[:, 2] > 0, wo_u[:, 2] < 0)
    weight = torch.where(ok[:, None], f / pdf.clamp_min(1e-12)[:, None], 0.0)
    return BSDFSample(wo=wo, weight=weight, pdf=torch.where(ok, pdf, 0.0),
                      delta=torch.zeros_like(ok))


def _alpha(mat, mid):
    r = mat.roughness[mid].clamp(0, 1)
    return (r * r).clamp_min(ALPHA_MIN)


class RoughDielectric(BSDF):
    name, kind = ROUGH_DIELECTRIC.name, ROUGH_DIELECTRIC.kind
    has_delta, has_smooth = False, True

    def sample(self, mat, mid, wi, u):
        return rough_dielectric_sample(mat.specular_color[mid], mat.ior[mid], _alpha(mat, mid), wi, u)

    def eval(self, mat, mid, wi, wo):
        return rough_dielectric_eval_pdf(mat.specular_color[mid], mat.ior[mid], _alpha(mat, mid), wi, wo)[0]

    def pdf(self, mat, mid, wi, wo):
        return rough_dielectric_eval_pdf(mat.specular_color[mid], mat.ior[mid], _alpha(mat, mid), wi, wo)[1]

    def albedo(self, mat, mid):
        return mat.specular_color[mid]
