"""The pbr (GGX metallic-roughness) BSDF: chi-square of sampling vs pdf, furnace, reciprocity."""

from __future__ import annotations

import math

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings
from torchpt.environment import Environment
from torchpt.geometry.transforms import trs
from torchpt.materials import ggx
from torchpt.materials.pbr import PBRParams, pbr_eval, pbr_pdf, pbr_sample
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder

from chi2 import chi2_test

CASES = [  # (base, metallic, roughness)
    (1.0, 0.0, 0.5), (1.0, 1.0, 0.3), (0.5, 0.5, 0.7), (0.2, 0.0, 0.2), (1.0, 1.0, 1.0),
]


def _params(n, base, metallic, roughness, dtype=torch.float64):
    return PBRParams(torch.full((n, 3), float(base), dtype=dtype), torch.full((n,), float(metallic), dtype=dtype),
                     torch.full((n,), float(roughness), dtype=dtype))


def _wi(n, cos_t, dtype=torch.float64, phi=0.3):
    s = math.sqrt(1 - cos_t * cos_t)
    return torch.tensor([[s * math.cos(phi), s * math.sin(phi), cos_t]], dtype=dtype).expand(n, 3)


class TestGGX:
    def test_d_normalised(self):
        # int D(h) cos(theta_h) d(omega_h) = 1
        g = torch.Generator().manual_seed(1)
        n = 400_000
        u = torch.rand(n, 2, generator=g, dtype=torch.float64)
        z = u[:, 0]
        r = (1 - z * z).sqrt()
        h = torch.stack([r * torch.cos(2 * math.pi * u[:, 1]), r * torch.sin(2 * math.pi * u[:, 1]), z], -1)
        for a in (0.3, 0.6, 1.0):
            est = (ggx.ggx_d(h, torch.full((n,), a, dtype=torch.float64)) * z).mean() * 2 * math.pi
            assert est.item() == pytest.approx(1.0, abs=0.02)

    @pytest.mark.parametrize("alpha", [0.1, 0.5, 1.0])
    def test_vndf_matches_its_pdf(self, alpha):
        wi = _wi(1, 0.6)

        def sample(u):
            a = torch.full((u.shape[0],), alpha, dtype=u.dtype)
            w = wi.expand(u.shape[0], 3)
            h = ggx.sample_vndf(w, a, u[:, :2])
            wo = ggx.reflect(w, h)
            return wo, ggx.vndf_reflect_pdf(w, h, a) * (wo[:, 2] > 0)

        def pdf(wo):
            a = torch.full((wo.shape[0],), alpha, dtype=wo.dtype)
            w = wi.expand(wo.shape[0], 3)
            return ggx.vndf_reflect_pdf(w, ggx.half_vector(w, wo), a) * (wo[:, 2] > 0)

        p, integral = chi2_test(sample, pdf, n=100_000, res=(16, 32), sub=16)
        assert p > 1e-3 and integral <= 1.0 + 1e-2


class TestAlbedoTable:
    def test_shipped_table_is_the_code_s_integral(self):
        """The shipped table against a fresh, coarser integration (256 lattice points an
        entry: within 3.2e-3 of the 16 384-point table; a table of other quantities, or a
        stale one, would be far off)."""
        A, B = ggx.shipped_albedo_table()
        A1, B1 = ggx.albedo_table(samples=256)
        assert float((A - A1).abs().max()) < 5e-3 and float((B - B1).abs().max()) < 5e-3
        assert float((A + B).max()) <= 1.0 + 1e-6 and float(A.min()) >= 0 and float(B.min()) >= 0

    def test_roughness_slope_is_continuous_at_the_knots(self):
        """Read linearly, the slope jumped at each knot (the gradient took one segment's,
        a finite difference across the knot the mean of two); Catmull-Rom's is C1."""
        n = ggx.LUT_SIZE
        knots = torch.arange(3, n - 3, dtype=torch.float64) / (n - 1)
        mu = torch.full_like(knots, 0.5)
        slopes = []
        for side in (-1e-7, 1e-7):
            r = (knots + side).requires_grad_(True)
            ggx.specular_albedo(mu, r, 0.04).sum().backward()
            slopes.append(r.grad)
        scale = float(slopes[0].abs().max())
        assert scale > 0.01 and float((slopes[0] - slopes[1]).abs().max()) < 1e-3 * scale


class TestPBR:
    @pytest.mark.parametrize("base,metallic,roughness", CASES)
    @pytest.mark.parametrize("cos_t", [0.25, 0.85])
    def test_chi2_sampling_matches_pdf(self, base, metallic, roughness, cos_t):
        n = 100_000
        wi = _wi(n, cos_t)
        p = _params(n, base, metallic, roughness)
        sample = lambda u: (lambda s: (s.wo, s.pdf))(pbr_sample(p, wi, u))  # noqa: E731
        pdf = lambda wo: pbr_pdf(_params(wo.shape[0], base, metallic, roughness), _wi(wo.shape[0], cos_t), wo)  # noqa: E731
        pval, integral = chi2_test(sample, pdf, n=n, res=(16, 32), sub=16)
        assert pval > 1e-3, pval
        assert integral <= 1.0 + 1e-2

    def test_weight_is_eval_over_pdf(self):
        n = 1000
        wi, p = _wi(n, 0.5), _params(n, 0.7, 0.4, 0.5)
        s = pbr_sample(p, wi, torch.rand(n, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
        ok = s.pdf > 0
        assert torch.allclose(s.weight[ok], (pbr_eval(p, wi, s.wo) / pbr_pdf(p, wi, s.wo)[:, None])[ok], rtol=1e-6)

    def test_reciprocity(self):
        g = torch.Generator().manual_seed(3)
        n = 2000
        a = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
        b = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
        a[:, 2] = a[:, 2].abs()
        b[:, 2] = b[:, 2].abs()
        p = PBRParams(torch.rand(n, 3, generator=g, dtype=torch.float64), torch.rand(n, generator=g, dtype=torch.float64),
                      torch.rand(n, generator=g, dtype=torch.float64))
        f_ab = pbr_eval(p, a, b) / b[:, 2:3]
        f_ba = pbr_eval(p, b, a) / a[:, 2:3]
        assert torch.allclose(f_ab, f_ba, rtol=1e-9, atol=1e-12)
        # two-sided: the lower hemisphere mirrors the upper one
        flip = torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
        assert torch.allclose(pbr_eval(p, a * flip, b * flip), pbr_eval(p, a, b))

    @pytest.mark.parametrize("metallic", [0.0, 1.0])
    @pytest.mark.parametrize("roughness", [0.05, 0.3, 0.7, 1.0])
    def test_furnace_never_above_one(self, metallic, roughness):
        n = 50_000
        g = torch.Generator().manual_seed(7)
        for cos_t in (0.05, 0.3, 0.7, 1.0):
            p = _params(n, 1.0, metallic, roughness)
            s = pbr_sample(p, _wi(n, cos_t), torch.rand(n, 3, generator=g, dtype=torch.float64))
            albedo = s.weight.mean(0)
            assert (albedo <= 1.0 + 0.01).all(), (cos_t, albedo)

    @pytest.mark.parametrize("cos_t", [0.1, 0.5, 1.0])
    def test_smooth_white_metal_conserves_energy(self, cos_t):
        n = 20_000
        p = _params(n, 1.0, 1.0, 0.05)
        s = pbr_sample(p, _wi(n, cos_t), torch.rand(n, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
        assert s.weight.mean().item() == pytest.approx(1.0, abs=5e-3)

    def test_white_dielectric_close_to_one(self):
        # Energy-preserving diffuse: the white dielectric loses only the specular lobe's
        # multiple-scattering share (little at moderate roughness).
        n = 50_000
        s = pbr_sample(_params(n, 1.0, 0.0, 0.5), _wi(n, 0.7),
                       torch.rand(n, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64))
        assert s.weight.mean().item() == pytest.approx(1.0, abs=0.02)


def _env_sphere(material, **params):
    b = SceneBuilder()
    m = b.add_material(material, **params)
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (2, 2, 2)), m)
    b.camera = Camera(eye=(0, 0, 3), lookat=(0, 0, 0), width=6, height=6, fov_y=30)
    b.background = Environment.constant(1.0)
    b.max_depth = 24
    return b.build()


@pytest.mark.parametrize("integrator", ["nee", "naive"])
def test_white_furnace_render(integrator):
    s = RenderSettings(integrator=integrator, russian_roulette=False)
    diffuse = torchpt.render(_env_sphere("diffuse", color=1.0), spp=8, settings=s).color
    if integrator == "naive":  # every path ends in the environment with weight exactly 1
        assert torch.allclose(diffuse, torch.ones_like(diffuse), atol=1e-5)
    assert abs(diffuse.mean().item() - 1) < 0.03
    metal = torchpt.render(_env_sphere("pbr", color=1.0, metallic=1.0, roughness=0.05), spp=8, settings=s).color
    assert abs(metal.mean().item() - 1) < 0.02
    rough = torchpt.render(_env_sphere("pbr", color=1.0, roughness=0.6), spp=8, settings=s).color
    assert rough.mean().item() < 1.03
