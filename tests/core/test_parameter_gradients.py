"""Gradients of the replayed render in each kind of scene parameter against central
finite differences with common random numbers (the same seed on both sides), on tiny
float64 scenes.

Where a parameter moves no path (colours, emission, texels of colour and emission
maps, the sky's texels, mesh vertices seen through a texture) the two agree sample by
sample, so a few samples suffice. Where it moves the sampled directions (roughness,
metallic, normal maps: the sampling is detached, see docs/inverse_rendering.md) they
agree in expectation: one pixel at many samples."""

from __future__ import annotations

import math

import pytest
import torch

import torchpt
from scenes_for_tests import trs
from torchpt.config import RenderSettings
from torchpt.environment import Environment
from torchpt.gradients import substitute
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder


def _smooth(n: int, m: int, phase: float = 0.0) -> torch.Tensor:
    """A smooth (H, W, 3) image in [0.2, 0.9]: bilinear lookups of it are smooth too."""
    y, x = torch.meshgrid(torch.linspace(0, 1, n), torch.linspace(0, 1, m), indexing="ij")
    return torch.stack([0.55 + 0.35 * torch.sin(2 * math.pi * (x + phase)),
                        0.55 + 0.35 * torch.cos(2 * math.pi * (y - phase)),
                        0.55 + 0.3 * torch.sin(2 * math.pi * (x + y))], -1).float()


def _directional(scene, name: str, tensor: torch.Tensor, direction: torch.Tensor, spp: int, h: float,
                 settings: RenderSettings, weight_seed: int = 0):
    """(gradient · direction, central difference along direction) of ⟨w, image⟩."""
    def image(value):
        s = substitute(scene, {id(tensor): value})
        return torchpt.render(s, spp=spp, settings=settings).color

    g = torch.Generator().manual_seed(weight_seed)
    leaf = tensor.detach().clone().requires_grad_(True)
    color = image(leaf)
    w = torch.rand(color.shape, generator=g, dtype=color.dtype)
    (w * color).sum().backward()
    grad = 0.0 if leaf.grad is None else float((leaf.grad * direction).sum())  # None: nothing depends on it
    with torch.no_grad():
        plus = float((w * image(tensor.detach() + h * direction)).sum())
        minus = float((w * image(tensor.detach() - h * direction)).sum())
    return grad, (plus - minus) / (2 * h)


def _close(grad: float, fd: float, rtol: float = 0.02):
    assert abs(fd) > 1e-6, "the finite difference is ~0: the test would not test anything"
    assert abs(grad - fd) <= rtol * abs(fd), f"gradient {grad:.6g} vs finite difference {fd:.6g}"


# ---------------------------------------------------------------------------- paths unchanged
def _lit_scene(depth=3):
    """A diffuse floor with a colour texture, a pbr sphere, a lamp with an emission map,
    under a lat-long sky."""
    b = SceneBuilder("lit", instancing=False)
    floor = b.add_material("diffuse", "floor", color=0.8)
    b.set_texture(floor, "base_color", _smooth(6, 6))
    ball = b.add_material("pbr", "ball", color=[0.7, 0.4, 0.2], roughness=0.5, metallic=0.3)
    lamp = b.add_material("emitter", "lamp", emission=3.0)
    b.set_texture(lamp, "emission", _smooth(4, 4, 0.3))
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (8, 0.1, 8)), floor)
    b.add_sphere(trs((0.8, 0.8, 0), (0, 0, 0), (1.4, 1.4, 1.4)), ball)
    b.add_cube(trs((-1, 3, 0.5), (30, 10, 0), (1.5, 0.2, 1.5)), lamp)
    b.background = Environment.from_image(_smooth(8, 16, 0.1))
    b.camera = Camera(eye=(0, 2.5, 4), lookat=(0, 0.5, 0), fov_y=60, width=6, height=4)
    b.max_depth = depth
    return b.build().to("cpu", torch.float64)


@pytest.fixture(scope="module")
def lit():
    return _lit_scene()


@pytest.mark.parametrize("name", ["materials.base_color", "materials.emission", "textures.0", "textures.1",
                                  "background.image"])
def test_parameters_that_move_no_path(lit, name):
    t = lit.parameters()[name]
    d = torch.rand(t.shape, generator=torch.Generator().manual_seed(1), dtype=t.dtype)
    if name == "materials.base_color":
        d[1] = 0.0  # the pbr row: its lobe choice depends on the colour (a sampling decision)
    if name == "materials.emission":
        d = d * (t > 0)  # a step below 0 would be an invalid scene
    grad, fd = _directional(lit, name, t, d, spp=2, h=1e-4, settings=RenderSettings(seed=3))
    _close(grad, fd, rtol=1e-3)


# ---------------------------------------------------------------------------- sampling moves
def _ball_scene(rm_texture=False):
    """One pbr sphere filling a small view under a smooth sky: one bounce, no occluders."""
    b = SceneBuilder("ball", instancing=False)
    ball = b.add_material("pbr", "ball", color=[0.8, 0.5, 0.3], roughness=0.7, metallic=0.5)
    if rm_texture:
        b.set_texture(ball, "roughness_metallic", 0.75 + 0.3 * _smooth(4, 8))  # roughness 0.6 in view
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (2, 2, 2)), ball)
    b.background = Environment.from_image(_smooth(16, 32, 0.2))
    b.camera = Camera(eye=(0, 0, 2.2), lookat=(0, 0, 0), fov_y=30, width=2, height=2)
    b.max_depth = 2
    return b.build().to("cpu", torch.float64)


@pytest.mark.slow
@pytest.mark.parametrize("name,rm,h", [("materials.roughness", False, 0.02), ("materials.metallic", False, 0.2),
                                       ("textures.0", True, 0.05)], ids=["roughness", "metallic", "rm-texture"])
def test_parameters_that_move_the_sampling(name, rm, h):
    """At 65536 samples of 4 pixels the gradient and the difference each carry ~0.5 %
    of noise. The image is linear in metallic (only the lobe choice, a sampling
    decision, is not), so its step can be large, which quiets the difference: each
    lobe choice it flips adds a jump divided by 2h. An albedo table read linearly in
    the roughness made the gradient take one segment's slope where the difference took
    the mean of two, 5-10 % apart at a roughness next to a knot (ggx.albedo_table)."""
    scene = _ball_scene(rm)
    t = scene.parameters()[name]
    d = torch.ones_like(t)
    grad, fd = _directional(scene, name, t, d, spp=65536, h=h, settings=RenderSettings(seed=11))
    _close(grad, fd, rtol=0.02)


def _normal_mapped_ball(material: str):
    """A sphere with a tilted, smoothly varying normal map, lit by a small lamp: the
    lamp's samples do not move with the normals, so the difference is not noisy."""
    b = SceneBuilder("normal-map", instancing=False)
    ball = (b.add_material("diffuse", "ball", color=[0.8, 0.5, 0.3]) if material == "diffuse" else
            b.add_material("pbr", "ball", color=[0.8, 0.5, 0.3], roughness=0.8, metallic=0.0))
    s = (_smooth(4, 8) - 0.55) / 0.35
    # Tangent-space x in [0.1, 0.3], y in [-0.3, -0.1]: away from the flat texel's snap to 0.
    b.set_texture(ball, "normal", torch.stack([0.6 + 0.05 * s[..., 0], 0.4 + 0.05 * s[..., 1],
                                               torch.full((4, 8), 0.9)], -1))
    b.add_sphere(trs((0, 0, 0), (0, 0, 0), (2, 2, 2)), ball)
    lamp = b.add_material("emitter", "lamp", emission=5.0)
    b.add_cube(trs((1.5, 1.5, 1.5), (45, 0, 45), (0.8, 0.05, 0.8)), lamp)
    b.camera = Camera(eye=(0, 0, 2.2), lookat=(0, 0, 0), fov_y=30, width=2, height=2)
    b.max_depth = 2
    return b.build().to("cpu", torch.float64)


@pytest.mark.slow
@pytest.mark.parametrize("material", ["diffuse", "pbr"])
def test_normal_map_texels(material):
    """The tilt of the shading normals (texels x and y): through the frame the BSDF is
    evaluated in, at a sampled direction held fixed in the world."""
    scene = _normal_mapped_ball(material)
    t = scene.parameters()["textures.0"]
    d = torch.zeros_like(t)
    d[..., :2] = 1.0
    grad, fd = _directional(scene, "textures.0", t, d, spp=8192, h=0.01, settings=RenderSettings(seed=1))
    _close(grad, fd, rtol=0.02)


# ---------------------------------------------------------------------------- vertex positions
def _quad_scene(textured: bool, size: float = 6.0):
    """A quad facing the camera, emitting a smooth texture (``textured``) or a constant."""
    b = SceneBuilder("quad", instancing=False)
    m = b.add_material("emitter", "quad", emission=1.0)
    if textured:
        b.set_texture(m, "emission", _smooth(8, 8))
    v = torch.tensor([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=torch.float64) * (size / 2)
    uv = torch.tensor([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=torch.float64)
    b.add_mesh(v, torch.tensor([[0, 1, 2], [0, 2, 3]]), None, m, uvs=uv)
    b.camera = Camera(eye=(0, 0, 3), lookat=(0, 0, 0), fov_y=50, width=8, height=8)
    b.max_depth = 1
    return b.build().to("cpu", torch.float64)


def test_vertex_positions_through_shading():
    """A textured quad filling the view slides sideways: only interior terms change the image."""
    scene = _quad_scene(textured=True)
    v = scene.triangles.vertices
    d = torch.zeros_like(v)
    d[..., 0], d[..., 1] = 1.0, 0.5
    grad, fd = _directional(scene, "triangles.vertices", v, d, spp=4, h=1e-4, settings=RenderSettings(seed=2))
    _close(grad, fd, rtol=1e-3)


def test_silhouettes_are_not_differentiated():
    """A uniform quad on black: moving it changes only the pixels its edges cross, which
    the interior gradient does not see (it is exactly 0)."""
    scene = _quad_scene(textured=False, size=1.5)
    v = scene.triangles.vertices
    d = torch.zeros_like(v)
    d[..., 0] = 1.0
    grad, fd = _directional(scene, "triangles.vertices", v, d, spp=64, h=0.05, settings=RenderSettings(seed=2))
    assert abs(fd) > 0.1 and grad == 0.0


def _fit_offset(textured: bool, steps: int = 30) -> float:
    scene = _quad_scene(textured, size=6.0 if textured else 1.5)
    base = scene.triangles.vertices.detach()
    x = torch.zeros(1, 1, 3, dtype=base.dtype)
    x[..., 0] = 1.0

    def image(offset, seed):
        s = substitute(scene, {id(scene.triangles.vertices): base + offset * x})
        return torchpt.render(s, spp=1, settings=RenderSettings(seed=seed)).color

    with torch.no_grad():
        target = image(torch.tensor(0.3, dtype=base.dtype), 999)
    offset = torch.zeros((), dtype=base.dtype, requires_grad=True)
    opt = torch.optim.Adam([offset], lr=0.05)
    decay = torch.optim.lr_scheduler.ExponentialLR(opt, 0.1 ** (1 / steps))
    for k in range(steps):
        opt.zero_grad()
        ((image(offset, k) - target) ** 2).mean().backward()
        opt.step()
        decay.step()
    return float(offset.detach())


def test_fitting_a_mesh_position_from_shading_only():
    """Interior gradients suffice where the texture moves over the pixels; they cannot
    move a uniform shape whose only signal is its silhouette."""
    assert abs(_fit_offset(textured=True) - 0.3) < 0.03
    assert _fit_offset(textured=False, steps=5) == 0.0


@pytest.mark.parametrize("move", ["translate", "rotate"])
def test_camera_pose(move):
    """The camera slides or turns over the textured quad that fills its view."""
    scene = _quad_scene(textured=True)
    pose = scene.parameters()["camera.pose"]
    assert torch.equal(pose, torch.eye(3, 4, dtype=pose.dtype))
    d = torch.zeros_like(pose)
    if move == "translate":
        d[:, 3] = torch.tensor([1.0, -0.5, 0.3])
    else:  # about y and x: a skew-symmetric step of R
        d[0, 2], d[2, 0], d[1, 2], d[2, 1] = 1.0, -1.0, 0.5, -0.5
    grad, fd = _directional(scene, "camera.pose", pose, d, spp=4, h=1e-4, settings=RenderSettings(seed=4))
    _close(grad, fd, rtol=1e-3)


def test_parameters_name_vertices_and_pose():
    scene = _quad_scene(textured=True)
    params = scene.parameters()
    assert params["triangles.vertices"] is scene.triangles.vertices
    assert params["camera.pose"] is scene.camera.pose and params["camera.pose"].shape == (3, 4)
