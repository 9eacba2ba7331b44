"""Rough dielectric (GGX reflection + refraction): chi-square, energy, generalised reciprocity."""

from __future__ import annotations

import math

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings
from torchpt.environment import Environment
from torchpt.geometry.transforms import trs
from torchpt.materials.rough_dielectric import rough_dielectric_eval_pdf, rough_dielectric_sample
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder

from chi2 import chi2_test


def _wi(n, cos_t, sign=1.0):
    s = math.sqrt(1 - cos_t * cos_t)
    return torch.tensor([[s * math.cos(0.3), s * math.sin(0.3), sign * cos_t]], dtype=torch.float64).expand(n, 3)


def _args(n, ior, rough):
    return (torch.ones(n, 3, dtype=torch.float64), torch.full((n,), ior, dtype=torch.float64),
            torch.full((n,), rough * rough, dtype=torch.float64))


@pytest.mark.parametrize("ior,rough,cos_t,side", [(1.5, 0.3, 0.7, 1), (1.5, 0.5, 0.3, 1), (1.5, 0.4, 0.8, -1),
                                                  (1.33, 0.7, 0.5, -1)])
def test_chi2_sampling_matches_pdf(ior, rough, cos_t, side):
    n = 100_000
    wi = _wi(n, cos_t, side)
    sample = lambda u: (lambda s: (s.wo, s.pdf))(rough_dielectric_sample(*_args(n, ior, rough), wi, u))  # noqa: E731
    pdf = lambda wo: rough_dielectric_eval_pdf(*_args(wo.shape[0], ior, rough), _wi(wo.shape[0], cos_t, side), wo)[1]  # noqa: E731
    p, integral = chi2_test(sample, pdf, n=n, res=(16, 32), sub=16)
    assert p > 1e-3, p
    assert integral <= 1.0 + 1e-2


@pytest.mark.parametrize("side", [1, -1])
def test_energy_at_most_one(side):
    n = 50_000
    for ior in (1.33, 1.5, 2.0):
        for rough in (0.1, 0.5, 1.0):
            for cos_t in (0.2, 0.9):
                wi = _wi(n, cos_t, side)
                s = rough_dielectric_sample(*_args(n, ior, rough), wi, torch.rand(n, 3, dtype=torch.float64))
                eta = ior if side > 0 else 1 / ior
                transmitted = s.wo[:, 2] * wi[:, 2] < 0
                # undo the radiance-compression factor 1 / eta^2 to get the energy balance R + T
                e = (s.weight[:, 0] * torch.where(transmitted, eta * eta, 1.0)).mean().item()
                assert e <= 1.0 + 0.01, (ior, rough, cos_t, e)


def test_generalised_reciprocity():
    g = torch.Generator().manual_seed(0)
    n, ior = 4000, 1.5
    a = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    t, io, al = _args(n, ior, 0.5)
    f_ab = rough_dielectric_eval_pdf(t, io, al, a, b)[0][:, 0] / b[:, 2].abs()
    f_ba = rough_dielectric_eval_pdf(t, io, al, b, a)[0][:, 0] / a[:, 2].abs()
    n_a = torch.where(a[:, 2] > 0, 1.0, ior)
    n_b = torch.where(b[:, 2] > 0, 1.0, ior)
    # radiance BSDF: f(a -> b) / n_a^2 = f(b -> a) / n_b^2
    assert torch.allclose(f_ab / n_a ** 2, f_ba / n_b ** 2, rtol=1e-7, atol=1e-10)
    assert (f_ab > 0).any() and ((a[:, 2] * b[:, 2] < 0) & (f_ab > 0)).any()


def test_renders_in_a_furnace():
    b = SceneBuilder()
    m = b.add_material("rough_dielectric", ior=1.5, roughness=0.4)
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (2, 2, 2)), m)
    b.camera = Camera(eye=(0, 0, 3), lookat=(0, 0, 0), width=6, height=6, fov_y=30)
    b.background = Environment.constant(1.0)
    b.max_depth = 32
    out = torchpt.render(b.build(), spp=8, settings=RenderSettings(russian_roulette=False)).color
    assert torch.isfinite(out).all() and 0.8 < out.mean().item() < 1.05
