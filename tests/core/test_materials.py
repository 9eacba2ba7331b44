"""Dielectric and Fresnel closed forms, BSDF sample weights."""

import math

import torch

from torchpt.materials.dielectric import dielectric_sample
from torchpt.materials.diffuse import diffuse_eval, diffuse_pdf, diffuse_sample
from torchpt.materials.fresnel import fresnel_dielectric, fresnel_schlick


def test_fresnel_normal_incidence_and_brewster():
    eta = torch.tensor([1.5])
    F, cos_t = fresnel_dielectric(torch.tensor([1.0]), eta)
    assert torch.allclose(F, torch.tensor([0.04]), atol=1e-6) and torch.allclose(cos_t, torch.tensor([1.0]))
    brewster = math.atan(1.5)
    F, _ = fresnel_dielectric(torch.tensor([math.cos(brewster)]), eta)
    # At Brewster's angle only the s-polarised half reflects.
    cos_i = math.cos(brewster)
    cos_t = math.sqrt(1 - (1 - cos_i**2) / 2.25)
    rs = ((cos_i - 1.5 * cos_t) / (cos_i + 1.5 * cos_t)) ** 2
    assert torch.allclose(F, torch.tensor([0.5 * rs]), atol=1e-6)


def test_total_internal_reflection_above_critical_angle():
    eta = torch.full((100,), 1 / 1.5)  # leaving glass
    crit = math.asin(1 / 1.5)
    theta = torch.linspace(0, math.pi / 2 - 1e-3, 100)
    F, cos_t = fresnel_dielectric(torch.cos(theta), eta)
    above = theta > crit + 1e-4
    assert (F[above] == 1).all() and (cos_t[above] == 0).all()
    assert (F[theta < crit - 1e-3] < 1).all()
    Fs, _ = fresnel_schlick(torch.cos(theta), eta)
    assert (Fs[above] == 1).all()


def test_fresnel_reciprocal_across_interface():
    theta_i = torch.linspace(0.01, 1.5, 50)
    F_in, cos_t = fresnel_dielectric(torch.cos(theta_i), torch.full((50,), 1.5))
    F_out, _ = fresnel_dielectric(cos_t, torch.full((50,), 1 / 1.5))
    assert torch.allclose(F_in, F_out, atol=1e-5)


def test_dielectric_sampling_conserves_energy():
    n = 200_000
    g = torch.Generator().manual_seed(3)
    for cos_i in (0.9, 0.3, -0.5, -0.95):
        wi = torch.tensor([[math.sqrt(1 - cos_i**2), 0.0, cos_i]]).expand(n, 3)
        u = torch.rand(n, generator=g)
        ior = torch.full((n,), 1.5)
        bs = dielectric_sample(torch.ones(n, 3), ior, torch.zeros(n), wi, u)
        assert torch.allclose(bs.wo.norm(dim=-1), torch.ones(n), atol=1e-5)
        reflected = bs.wo[:, 2] * wi[:, 2] > 0
        eta = 1.5 if cos_i > 0 else 1 / 1.5
        F, _ = fresnel_dielectric(torch.tensor([abs(cos_i)]), torch.tensor([eta]))
        assert abs(reflected.float().mean() - F) < 5 * math.sqrt(F * (1 - F) / n) + 1e-6
        # Reflect weight 1, refract weight 1/eta^2 (radiance): flux F + (1 - F) = 1 for white glass.
        w = bs.weight[:, 0]
        assert torch.allclose(w[reflected], torch.ones(1))
        if (~reflected).any():
            assert torch.allclose(w[~reflected] * eta * eta, torch.ones(1), atol=1e-5)
            # Snell's law: sin_t = sin_i / eta.
            sin_t = bs.wo[~reflected, :2].norm(dim=-1)
            assert torch.allclose(sin_t, torch.tensor(math.sqrt(1 - cos_i**2) / eta), atol=1e-5)


def test_diffuse_weight_is_eval_over_pdf():
    n = 1000
    g = torch.Generator().manual_seed(0)
    wi = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    albedo = torch.rand(n, 3, generator=g)
    bs = diffuse_sample(albedo, wi, torch.rand(n, 2, generator=g))
    ok = bs.pdf > 0
    f = diffuse_eval(albedo, wi, bs.wo)
    assert torch.allclose(bs.weight[ok], (f / bs.pdf[:, None])[ok], rtol=1e-4)
    assert torch.allclose(diffuse_pdf(wi, bs.wo), bs.pdf)
    assert (bs.wo[:, 2] * wi[:, 2] >= 0).all()
