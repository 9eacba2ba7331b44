"""Perfect specular reflection, tinted."""

from __future__ import annotations

import torch

from torchpt.rays import rows

from torchpt.materials.base import BSDF, BSDFSample, reflect_local
from torchpt.materials.registry import MIRROR


def mirror_sample(tint: torch.Tensor, wi: torch.Tensor) -> BSDFSample:
    wo = reflect_local(wi)
    ones = torch.ones_like(wi[:, 0])
    return BSDFSample(wo=wo, weight=tint, pdf=ones, delta=ones > 0)


class Mirror(BSDF):
    name, kind = MIRROR.name, MIRROR.kind
    has_delta, has_smooth = True, False

    def sample(self, mat, mid, wi, u):
        return mirror_sample(rows(mat.specular_color, mid), wi)

    def albedo(self, mat, mid):
        return rows(mat.specular_color, mid)
