"""The environment light: orientation, pdf normalisation, chi-square of sampling, MIS in renders."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings
from torchpt.environment import Environment, direction_to_uv, uv_to_direction
from torchpt.geometry.transforms import trs
from torchpt.lights import LightSampler
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder

from chi2 import chi2_pvalue, chi2_test


def _image(H=8, W=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(H, W, 3, generator=g) * 0.2
    img[2, 5] = torch.tensor([30.0, 20.0, 10.0])  # a sun
    img[H - 1, 0] = 5.0
    return img


def test_orientation():
    d = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    uv = direction_to_uv(d)
    assert uv[0, 1].item() == pytest.approx(0.0)  # +Y: top row
    assert uv[1].tolist() == pytest.approx([0.5, 0.5])  # -Z: image centre
    assert uv[2].tolist() == pytest.approx([0.75, 0.5])  # +X: three quarters across
    assert uv[3, 0].item() % 1.0 == pytest.approx(0.0, abs=1e-6) or uv[3, 0].item() == pytest.approx(1.0)
    g = torch.Generator().manual_seed(1)
    r = torch.nn.functional.normalize(torch.randn(100, 3, generator=g, dtype=torch.float64), dim=-1)
    assert torch.allclose(uv_to_direction(direction_to_uv(r)), r, atol=1e-9)


def test_lookup_centre_of_pixel():
    img = _image()
    env = Environment.from_image(img, scale=2.0)
    # centre of pixel (row 2, col 5)
    uv = torch.tensor([[(5 + 0.5) / 16, (2 + 0.5) / 8]])
    assert torch.allclose(env.eval(uv_to_direction(uv)), img[2, 5] * 2, rtol=1e-4)


@pytest.mark.parametrize("constant", [False, True])
def test_pdf_integrates_to_one_and_matches_samples(constant):
    env = Environment.constant([1.0, 2.0, 3.0]) if constant else Environment.from_image(_image().double())
    if not constant:
        env = Environment(**{k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in vars(env).items()})
    p, integral = chi2_test(lambda u: env.sample(u[:, :2]), env.pdf, n=200_000, res=(16, 32), sub=16, up=1)
    assert integral == pytest.approx(1.0, abs=1e-2)  # coarse: pixel edges do not align with the bins
    if constant:
        assert p > 1e-3, p
    # Exact-grid integral in (u, v): d(omega) = 2 pi^2 sin(pi v) du dv, midpoints aligned with the pixels.
    n_u, n_v = 16 * 16, 8 * 16
    u = (torch.arange(n_u, dtype=torch.float64) + 0.5) / n_u
    v = (torch.arange(n_v, dtype=torch.float64) + 0.5) / n_v
    V, U = torch.meshgrid(v, u, indexing="ij")
    uv = torch.stack([U.reshape(-1), V.reshape(-1)], -1)
    dens = env.pdf(uv_to_direction(uv)) * 2 * math.pi ** 2 * torch.sin(math.pi * uv[:, 1])
    assert dens.mean().item() == pytest.approx(1.0, abs=1e-3)
    if not constant:  # chi-square on bins aligned with the pixels (2 x 2 bins per pixel)
        n = 200_000
        d, _ = env.sample(torch.rand(n, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64))
        suv = direction_to_uv(d)
        bu, bv = 32, 16
        iu = (suv[:, 0] % 1.0 * bu).floor().long().clamp(0, bu - 1)
        iv = (suv[:, 1] * bv).floor().long().clamp(0, bv - 1)
        obs = torch.bincount(iv * bu + iu, minlength=bu * bv).double().numpy()
        exp = (dens.reshape(bv, n_v // bv, bu, n_u // bu).mean((1, 3)) / (bu * bv) * n).numpy().reshape(-1)
        assert chi2_pvalue(obs, exp) > 1e-3
    d, pdf = env.sample(torch.rand(1000, 2, dtype=torch.float64))
    assert torch.allclose(pdf, env.pdf(d), rtol=1e-6)


def _sky(H=16, W=32):
    """A smooth sky: bright zenith, dark ground, one broad warm patch."""
    v = (torch.arange(H) + 0.5) / H
    img = (1.5 * (1 - v))[:, None, None].expand(H, W, 3).clone()
    img[3:6, 10:15] = torch.tensor([6.0, 4.0, 2.0])
    return img


def _env_scene(material="diffuse", env=None, **params):
    b = SceneBuilder()
    m = b.add_material(material, **params)
    b.add_cube(trs((0, -0.5, 0), (0, 0, 0), (6, 1, 6)), m)
    b.add_sphere(trs((0, 0.6, 0), (0, 0, 0), (1.2, 1.2, 1.2)), m)
    b.camera = Camera(eye=(0, 2, 3), lookat=(0, 0.3, 0), width=8, height=6, fov_y=60)
    b.background = env or Environment.from_image(_sky())
    b.max_depth = 4
    return b.build()


@pytest.mark.parametrize("material,params", [("diffuse", {"color": 0.7}),
                                             ("pbr", {"color": 0.8, "metallic": 0.5, "roughness": 0.4})])
def test_nee_agrees_with_naive_under_an_environment(material, params):
    scene = _env_scene(material, **params)
    nee = torchpt.render(scene, spp=64, settings=RenderSettings(integrator="nee", seed=1)).color
    naive = torchpt.render(scene, spp=64, settings=RenderSettings(integrator="naive", seed=2)).color
    assert nee.mean().item() == pytest.approx(naive.mean().item(), rel=0.05)


def test_environment_in_light_sampler_with_area_lights():
    b = SceneBuilder()
    light = b.add_material("emitter", emission=5.0)
    m = b.add_material("diffuse")
    b.add_cube(trs((0, 3, 0), (0, 0, 0), (1, 0.1, 1)), light)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (4, 0.1, 4)), m)
    b.background = Environment.constant(0.5)
    ls = LightSampler(b.build())
    assert 0.1 <= ls.p_env <= 0.9 and ls.num_lights == 13
    assert ls.pmf.sum().item() == pytest.approx(1 - ls.p_env, rel=1e-5)
    s = ls.sample(torch.zeros(2000, 3) + torch.tensor([0.0, 1.0, 0.0]), torch.rand(2000, 3))
    is_env = torch.isinf(s.distance)
    assert 0 < is_env.float().mean().item() < 1
    assert torch.allclose(s.pdf[is_env], ls.env_pdf(s.direction[is_env]))


def test_camera_looking_down_minus_z_sees_the_image_centre():
    H, W = 8, 16
    img = torch.zeros(H, W, 3)
    img[:, W // 2 - 1: W // 2 + 1] = torch.tensor([1.0, 0.0, 0.0])  # centre columns: red
    img[0] = torch.tensor([0.0, 0.0, 1.0])                            # top row (zenith): blue
    b = SceneBuilder()
    m = b.add_material("diffuse")
    b.add_sphere(trs((0, 0, 50), (0, 0, 0), (1, 1, 1)), m)  # behind the camera
    b.camera = Camera(eye=(0, 0, 0), lookat=(0, 0, -1), width=5, height=5, fov_y=10)
    b.background = Environment.from_image(img)
    out = torchpt.render(b.build(), spp=1, settings=RenderSettings(antialias=False)).color
    assert out[2, 2].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-4)
    b.camera = Camera(eye=(0, 0, 0), lookat=(0, 1, 0), up=(0, 0, -1), width=3, height=3, fov_y=5)
    up = torchpt.render(b.build(), spp=1, settings=RenderSettings(antialias=False)).color
    assert up[1, 1, 2].item() == pytest.approx(1.0, abs=1e-3)


def test_normal_mapped_furnace_does_not_gain_energy():
    from torchpt.textures import load_texture
    normal, _ = load_texture(Path(__file__).resolve().parents[2] / "examples" / "textures" / "brick_normal.png",
                             srgb=False)
    b = SceneBuilder()
    m = b.add_material("diffuse", color=1.0)
    b.set_texture(m, "normal", normal)
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (2, 2, 2)), m)
    b.camera = Camera(eye=(0, 0, 3), lookat=(0, 0, 0), width=8, height=8, fov_y=30)
    b.background = Environment.constant(1.0)
    b.max_depth = 16
    out = torchpt.render(b.build(), spp=8, settings=RenderSettings(integrator="naive", russian_roulette=False)).color
    assert out.max().item() <= 1.0 + 1e-5 and out.mean().item() > 0.8


def test_uint8_environment_image_is_srgb_decoded():
    """A uint8 environment image is an 8-bit sRGB picture, as an 8-bit file would be."""
    from torchpt.tonemap import srgb_to_linear

    px = torch.tensor([[[0, 128, 255], [30, 60, 90]]], dtype=torch.uint8)
    env = Environment.from_image(px)
    torch.testing.assert_close(env.image, srgb_to_linear(px.float() / 255))
    assert float(env.image.max()) == pytest.approx(1.0)
