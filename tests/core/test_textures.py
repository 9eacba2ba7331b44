"""Texture lookup, tangent frames, normal mapping, and textured rendering."""

from __future__ import annotations


import numpy as np
import pytest
import torch

import torchpt
from torchpt.config import RenderSettings
from torchpt.geometry.tangents import vertex_tangents
from torchpt.geometry.transforms import trs
from torchpt.io.images import write_image
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder
from torchpt.textures import TextureSet, apply_normal_map, bilinear, load_texture

# A 2x3 image (H=2, W=3); row 0 is the top row of the file.
IMG = torch.tensor([[[0.0] * 3, [1.0] * 3, [2.0] * 3],
                    [[3.0] * 3, [4.0] * 3, [5.0] * 3]], dtype=torch.float64)


def uv_of(col, row, W=3, H=2):
    """uv of the centre of texel (col, row): v = 0 is the bottom of the image (OBJ)."""
    return [(col + 0.5) / W, 1 - (row + 0.5) / H]


class TestBilinear:
    def test_texel_centres_and_midpoints(self):
        uv = torch.tensor([uv_of(0, 0), uv_of(2, 1), uv_of(1, 0), uv_of(0.5, 0), uv_of(1, 0.5)], dtype=torch.float64)
        out = bilinear(IMG, uv, "clamp")[:, 0]
        assert out.tolist() == pytest.approx([0.0, 5.0, 1.0, 0.5, 2.5])

    def test_v_zero_is_bottom_row(self):
        out = bilinear(IMG, torch.tensor([[0.5, 0.0], [0.5, 1.0]], dtype=torch.float64), "clamp")[:, 0]
        assert out.tolist() == pytest.approx([4.0, 1.0])

    def test_wrap_and_clamp(self):
        # Halfway between the last and (wrapped) first column / the edge column.
        uv = torch.tensor([[1.0, 1 - 0.25], [0.0, 1 - 0.25], [1.0 + uv_of(1, 0)[0], uv_of(1, 0)[1]]],
                          dtype=torch.float64)
        wrap = bilinear(IMG, uv, "wrap")[:, 0]
        clamp = bilinear(IMG, uv, "clamp")[:, 0]
        assert wrap.tolist() == pytest.approx([1.0, 1.0, 1.0])  # (2 + 0) / 2; u + 1 == u
        assert clamp.tolist() == pytest.approx([2.0, 0.0, 2.0])
        with pytest.raises(ValueError, match="mode"):
            bilinear(IMG, uv, "mirror")

    def test_differentiable_in_texels(self):
        img = torch.rand(3, 4, 3, dtype=torch.float64, requires_grad=True)
        uv = torch.rand(7, 2, dtype=torch.float64) * 3 - 1
        assert torch.autograd.gradcheck(lambda t: bilinear(t, uv, "wrap"), (img,))
        assert torch.autograd.gradcheck(lambda t: bilinear(t, uv, "clamp"), (img,))

    def test_texture_set_lookup_by_id(self):
        ts = TextureSet()
        ts.add(IMG.clone(), "a")
        ts.add(torch.full((1, 1, 3), 7.0, dtype=torch.float64), "b", mode="clamp")
        ids = torch.tensor([1, -1, 0, 1])
        uv = torch.tensor([[0.3, 0.3], [0.5, 0.5], uv_of(2, 1), [0.9, 0.1]], dtype=torch.float64)
        out = ts.lookup(ids, uv, default=0.25)[:, 0]
        assert out.tolist() == pytest.approx([7.0, 0.25, 5.0, 7.0])


def test_load_texture_srgb_and_linear(tmp_path):
    a = np.zeros((2, 2, 3), np.float32)
    a[0, 0] = 0.5
    a[1, 1] = 1.0
    write_image(tmp_path / "t.png", a)
    write_image(tmp_path / "t.exr", a)
    srgb, f8 = load_texture(tmp_path / "t.png", srgb=True)
    lin, _ = load_texture(tmp_path / "t.png", srgb=False)
    exr, ff = load_texture(tmp_path / "t.exr", srgb=True)
    assert not f8 and ff
    v = 128 / 255
    assert srgb[0, 0, 0].item() == pytest.approx(((v + 0.055) / 1.055) ** 2.4, rel=1e-5)
    assert lin[0, 0, 0].item() == pytest.approx(v, rel=1e-6)
    assert exr[0, 0, 0].item() == 0.5 and srgb[1, 1, 0].item() == pytest.approx(1.0)


def test_uint8_tensors_decode_like_8bit_files(tmp_path):
    """An 8-bit image handed over as a uint8 tensor or array gives the same texels as the
    same pixels read from a PNG: divided by 255, sRGB-decoded in colour slots only.
    Float tensors stay linear values."""
    px = np.array([[[0, 128, 255], [64, 200, 10]]], np.uint8)
    write_image(tmp_path / "t.png", px.astype(np.float32) / 255)
    b = SceneBuilder()
    from_png = [b.textures.images[b.add_texture(tmp_path / "t.png", slot)] for slot in ("base_color", "normal")]
    from_u8 = [b.textures.images[b.add_texture(torch.from_numpy(px), slot)] for slot in ("base_color", "normal")]
    from_np = [b.textures.images[b.add_texture(px, slot, label="px")] for slot in ("base_color", "normal")]
    for png, u8, arr in zip(from_png, from_u8, from_np):
        torch.testing.assert_close(u8, png, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(arr, png, rtol=1e-6, atol=1e-7)
    assert from_u8[0][0, 1, 0].item() == pytest.approx(((64 / 255 + 0.055) / 1.055) ** 2.4, rel=1e-5)
    assert from_u8[1][0, 1, 0].item() == pytest.approx(64 / 255, rel=1e-6)
    assert float(from_u8[0].max()) == pytest.approx(1.0)
    lin = b.textures.images[b.add_texture(torch.tensor([[[0.5, 2.0, 0.0]]]), "base_color")]
    assert lin.tolist() == [[[0.5, 2.0, 0.0]]]


class TestTangents:
    def _grid(self, n=6, warp=0.3):
        x, y = torch.meshgrid(torch.linspace(0, 1, n, dtype=torch.float64), torch.linspace(0, 1, n, dtype=torch.float64),
                              indexing="ij")
        z = warp * torch.sin(3 * x) * torch.cos(2 * y)
        v = torch.stack([x, y, z], -1).reshape(-1, 3)
        uv = torch.stack([x, y], -1).reshape(-1, 2)
        idx = torch.arange(n * n).reshape(n, n)
        a, b, c, d = idx[:-1, :-1].reshape(-1), idx[1:, :-1].reshape(-1), idx[1:, 1:].reshape(-1), idx[:-1, 1:].reshape(-1)
        f = torch.cat([torch.stack([a, b, c], -1), torch.stack([a, c, d], -1)])
        fn = torch.linalg.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        vn = torch.zeros_like(v).index_add_(0, f.reshape(-1), fn.repeat_interleave(3, 0))
        return v, f, torch.nn.functional.normalize(vn, dim=-1), uv

    def test_orthonormal_with_sign(self):
        v, f, n, uv = self._grid()
        t = vertex_tangents(v, f, n, uv)
        assert torch.allclose(t[:, :3].norm(dim=-1), torch.ones(len(v), dtype=torch.float64))
        assert (t[:, :3] * n).sum(-1).abs().max() < 1e-12
        assert (t[:, 3] == 1).all()  # u along +x, v along +y, n along +z: right-handed
        assert (t[:, 0] > 0.5).all()  # the tangent follows +u
        t_m = vertex_tangents(v, f, n, uv * torch.tensor([1.0, -1.0], dtype=torch.float64))
        assert (t_m[:, 3] == -1).all()  # mirrored v flips the bitangent sign

    def test_flat_normal_map_is_identity(self):
        g = torch.Generator().manual_seed(0)
        n = torch.nn.functional.normalize(torch.randn(100, 3, generator=g), dim=-1)
        tan = torch.cat([torch.randn(100, 3, generator=g), torch.ones(100, 1)], -1)
        for texel in ([0.5, 0.5, 1.0], [128 / 255, 128 / 255, 1.0]):
            out = apply_normal_map(n, n, tan, torch.tensor([texel]).expand(100, 3))
            assert torch.equal(out, n)

    def test_mapped_normal_follows_tangent_and_stays_above_horizon(self):
        n = torch.tensor([[0.0, 0.0, 1.0]])
        tan = torch.tensor([[1.0, 0.0, 0.0, 1.0]])
        out = apply_normal_map(n, n, tan, torch.tensor([[1.0, 0.5, 0.5]]))  # m = (1, 0, 0): along +T
        assert out[0, 0] > 0.99 and out[0, 2] > 0  # clamped just above the horizon
        up = apply_normal_map(n, n, tan, torch.tensor([[0.5, 1.0, 0.5 + 1e-3]]))  # along +B = cross(n, T) = +y
        assert up[0, 1] > 0.99


def _quad_scene(normal_map=None, color_map=None, nee=True):
    b = SceneBuilder()
    light = b.add_material("emitter", emission=4.0)
    m = b.add_material("diffuse", color=0.8)
    if normal_map is not None:
        b.set_texture(m, "normal", normal_map)
    if color_map is not None:
        b.set_texture(m, "base_color", color_map)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (4, 0.1, 4)), m)
    b.add_sphere(trs((0, 3, 0), (0, 0, 0), (1, 1, 1)), light)
    b.camera = Camera(eye=(0, 2, 3), lookat=(0, 0, 0), width=8, height=8, fov_y=60)
    b.max_depth = 3
    return b.build()


def test_flat_normal_map_renders_identically():
    s = RenderSettings(seed=3)
    plain = torchpt.render(_quad_scene(), spp=2, settings=s).color
    flat = torchpt.render(_quad_scene(normal_map=torch.tensor([0.5, 0.5, 1.0]).expand(4, 4, 3).clone()),
                          spp=2, settings=s).color
    assert torch.allclose(plain, flat, atol=1e-6)


def test_color_map_scales_radiance_and_gradients_reach_texels():
    tex = torch.full((2, 2, 3), 0.5)
    s = RenderSettings(seed=1, max_depth=2)
    plain = torchpt.render(_quad_scene(), spp=2, settings=s).color
    half = torchpt.render(_quad_scene(color_map=tex), spp=2, settings=s).color
    assert torch.allclose(half, plain * 0.5, atol=1e-5)  # depth 2: one diffuse bounce
    scene = _quad_scene(color_map=tex)
    t = scene.parameters()["textures.0"].requires_grad_(True)
    torchpt.render(scene, spp=1, settings=s).color.sum().backward()
    assert t.grad is not None and t.grad.abs().sum() > 0


def test_no_textures_no_lookups(monkeypatch):
    calls = []
    orig = TextureSet.lookup
    monkeypatch.setattr(TextureSet, "lookup", lambda self, *a, **k: calls.append(1) or orig(self, *a, **k))
    torchpt.render(_quad_scene(), spp=1)
    assert not calls
    torchpt.render(_quad_scene(color_map=torch.ones(2, 2, 3)), spp=1)
    assert calls


@pytest.mark.parametrize("lamp", ["cube", "sphere"])
def test_textured_emitter_nee_agrees_with_naive(lamp):
    img = torch.zeros(4, 4, 3)
    img[:2] = torch.tensor([4.0, 2.0, 1.0])  # top half of the texture glows
    b = SceneBuilder()
    light = b.add_material("emitter", emission=2.0)
    b.set_texture(light, "emission", img)
    m = b.add_material("diffuse", color=0.8)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (6, 0.1, 6)), m)
    shape = trs((0, 2.5, 0), (30, 0, 20), (1.5, 1.5, 1.5))
    b.add_cube(shape, light) if lamp == "cube" else b.add_sphere(shape, light)
    b.camera = Camera(eye=(0, 2, 5), lookat=(0, 0, 0), width=8, height=6, fov_y=60)
    b.max_depth = 2
    scene = b.build()
    from torchpt.lights import LightSampler
    assert LightSampler(scene).num_lights > 0
    nee = torchpt.render(scene, spp=768, settings=RenderSettings(integrator="nee", seed=1)).color
    naive = torchpt.render(scene, spp=768, settings=RenderSettings(integrator="naive", seed=2)).color
    assert nee.mean().item() == pytest.approx(naive.mean().item(), rel=0.04)
