"""Lambertian diffuse BSDF (two-sided), cosine-weighted sampling."""

from __future__ import annotations

import math

import torch

from torchpt.rays import rows

from torchpt.materials.base import BSDF, BSDFSample, same_hemisphere
from torchpt.materials.registry import DIFFUSE
from torchpt.sampling import cosine_hemisphere


def diffuse_sample(albedo: torch.Tensor, wi: torch.Tensor, u: torch.Tensor) -> BSDFSample:
    """Cosine-weighted wo on the side of ``wi``; weight = albedo (N, 3)."""
    wo = cosine_hemisphere(u)
    side = torch.where(wi[:, 2] < 0, -1.0, 1.0).to(wo.dtype)
    wo = torch.cat([wo[:, :2], wo[:, 2:] * side[:, None]], dim=-1)
    pdf = wo[:, 2].abs() / math.pi
    ok = pdf > 0
    weight = torch.where(ok[:, None], albedo, 0.0)
    return BSDFSample(wo=wo, weight=weight, pdf=pdf, delta=torch.zeros_like(ok))


def diffuse_eval(albedo: torch.Tensor, wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
    ok = same_hemisphere(wi, wo)
    return torch.where(ok[:, None], albedo * (wo[:, 2:].abs() / math.pi), 0.0)


def diffuse_pdf(wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
    ok = same_hemisphere(wi, wo)
    return torch.where(ok, wo[:, 2].abs() / math.pi, 0.0)


class Diffuse(BSDF):
    name, kind = DIFFUSE.name, DIFFUSE.kind

    def sample(self, mat, mid, wi, u):
        return diffuse_sample(rows(mat.base_color, mid), wi, u[:, 1:3])

    def eval(self, mat, mid, wi, wo):
        return diffuse_eval(rows(mat.base_color, mid), wi, wo)

    def pdf(self, mat, mid, wi, wo):
        return diffuse_pdf(wi, wo)
