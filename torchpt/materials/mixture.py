"""The ``.txt`` format's probabilistic material: mirror, dielectric or diffuse per event.

BSDF = p_reflect * mirror(specular_color) + p_refract * dielectric(specular_color, ior)
     + (1 - p_reflect - p_refract) * diffuse(base_color). A lobe is picked with
its probability, so the sample weight is that lobe's own weight.
"""

from __future__ import annotations

import torch

from torchpt.rays import rows

from torchpt.materials.base import BSDF, BSDFSample
from torchpt.materials.dielectric import dielectric_sample
from torchpt.materials.diffuse import diffuse_eval, diffuse_pdf, diffuse_sample
from torchpt.materials.mirror import mirror_sample
from torchpt.materials.registry import MIXTURE


class Mixture(BSDF):
    name, kind = MIXTURE.name, MIXTURE.kind
    has_delta, has_smooth = True, True

    def sample(self, mat, mid, wi, u):
        p_refl, p_refr = rows(mat.p_reflect, mid), rows(mat.p_refract, mid)
        spec = rows(mat.specular_color, mid)
        u0 = u[:, 0]
        d = diffuse_sample(rows(mat.base_color, mid), wi, u[:, 1:3])
        m = mirror_sample(spec, wi)
        # Reuse u0 for the Fresnel choice, rescaled to [0, 1) within the dielectric's slice.
        u_fr = ((u0 - p_refl) / p_refr.clamp_min(1e-12)).clamp(0.0, 1.0 - 2**-24)
        g = dielectric_sample(spec, rows(mat.ior, mid), rows(mat.schlick, mid), wi, u_fr)
        is_m = (u0 < p_refl)[:, None]
        is_g = ((u0 >= p_refl) & (u0 < p_refl + p_refr))[:, None]
        wo = torch.where(is_m, m.wo, torch.where(is_g, g.wo, d.wo))
        weight = torch.where(is_m, m.weight, torch.where(is_g, g.weight, d.weight))
        p_diff = (1.0 - p_refl - p_refr).clamp_min(0.0)
        delta = (is_m | is_g)[:, 0]
        pdf = torch.where(delta, 1.0, d.pdf * p_diff)
        return BSDFSample(wo=wo, weight=weight, pdf=pdf, delta=delta)

    def eval(self, mat, mid, wi, wo):
        p_diff = (1.0 - rows(mat.p_reflect, mid) - rows(mat.p_refract, mid)).clamp_min(0.0)
        return diffuse_eval(rows(mat.base_color, mid), wi, wo) * p_diff[:, None]

    def pdf(self, mat, mid, wi, wo):
        p_diff = (1.0 - rows(mat.p_reflect, mid) - rows(mat.p_refract, mid)).clamp_min(0.0)
        return diffuse_pdf(wi, wo) * p_diff

    def albedo(self, mat, mid):
        p_s = (rows(mat.p_reflect, mid) + rows(mat.p_refract, mid))[:, None]
        return (1 - p_s) * rows(mat.base_color, mid) + p_s * rows(mat.specular_color, mid)
