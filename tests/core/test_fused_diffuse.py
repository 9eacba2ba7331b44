"""The fused diffuse bounce (torchpt/fused/diffuse_nee.py) against the torch reference:
the same random numbers give the same image to float rounding, on the compacting and
the fixed-shape loop, with one or several lights, culled groups or single faces, and
smooth shading normals. The C kernel in this process; the Triton kernel through
Triton's CPU interpreter in a fresh one (on a GPU the CUDA tests render with it)."""

import pytest
import torch

import torchpt
from torchpt.camera import Camera
from torchpt.config import RenderSettings
from torchpt.environment import Environment
from torchpt.fused import diffuse_nee, triangle_surfaces
from torchpt.geometry.surface import SurfaceEvaluator
from torchpt.geometry.transforms import trs
from torchpt.integrator import PathTracer
from torchpt.options import TracerOptions
from torchpt.scene_builder import SceneBuilder
from tests.triton_interpreter import needs_triton, run_interpreted

LAMPS = r"""
def lamps():
    # A box lit by a closed cube (a culled group) and three single quads of other
    # colours (groups of their own: a choice by power among four), over a bumpy floor
    # whose vertex normals tilt away from its faces.
    b = SceneBuilder("lamps")
    white, red = b.add_material("diffuse", color=0.8), b.add_material("diffuse", color=[0.9, 0.3, 0.2])
    b.add_cube(trs((0, 10, 0), (0, 0, 90), (0.01, 10, 10)), white)
    b.add_cube(trs((0, 5, -5), (0, 90, 0), (0.01, 10, 10)), red)
    b.add_cube(trs((-2, 8, 0), (20, 10, 0), (1, 0.3, 1)), b.add_material("emitter", emission=[4, 4, 3]))
    for k, x in enumerate((-3.0, 1.0, 3.5)):
        em = b.add_material("emitter", emission=[1 + 2 * k, 2, 0.5 + k])
        v = torch.tensor([[x, 9.0, -1], [x + 1, 9.0, -1], [x + 1, 9.2, 1], [x, 9.2, 1]])
        b.add_mesh(v, torch.tensor([[0, 2, 1], [0, 3, 2]]), None, em)
    g = torch.linspace(-5, 5, 9)
    xx, zz = torch.meshgrid(g, g, indexing="ij")
    v = torch.stack([xx, 0.3 * torch.sin(xx) * torch.cos(zz), zz], -1).reshape(-1, 3)
    nrm = torch.stack([-0.3 * torch.cos(xx) * torch.cos(zz) + 0.2, torch.ones_like(xx), 0.3 * torch.sin(xx) * torch.sin(zz)], -1)
    nrm = (nrm / nrm.norm(dim=-1, keepdim=True)).reshape(-1, 3)
    f = [[i * 9 + j, i * 9 + j + 1, (i + 1) * 9 + j] for i in range(8) for j in range(8)]
    f += [[i * 9 + j + 1, (i + 1) * 9 + j + 1, (i + 1) * 9 + j] for i in range(8) for j in range(8)]
    b.add_mesh(v, torch.tensor(f), None, white, normals=nrm, uvs=torch.stack([xx, zz], -1).reshape(-1, 2) * 0.1)
    b.add_sphere(trs((1, 2, 0), (0, 0, 0), (2, 2, 2)), white)
    b.camera = Camera(eye=(0, 5, 10.5), lookat=(0, 3, 0), up=(0, 1, 0), fov_y=80, width=20, height=20)
    b.max_depth = 4
    return b.build()

"""

COMPARE = r"""
def compare_surfaces(sc, fast, ref, n, tracer):
    # fast and ref surfaces, field by field, at the hits of n random rays: (fast's, hits)
    from torchpt.geometry.accel_testing import random_rays, scene_bounds
    lo, hi = scene_bounds(sc)
    o, d = random_rays(lo, hi, n, seed=2)
    hit = tracer.accel.closest_hit(o, d)
    keep = (hit.prim >= 0).nonzero().squeeze(1)
    o, d, hit = o[keep], d[keep], hit.select(keep)
    a, b = fast(o, d, hit), ref(o, d, hit)
    for k in ("position", "geo_normal", "shading_normal", "uv"):
        torch.testing.assert_close(getattr(a, k), getattr(b, k), rtol=1e-5, atol=1e-5, msg=k)
    assert torch.equal(a.material, b.material) and torch.equal(a.front_face, b.front_face)
    return a, hit

"""

SCRIPT = r"""
import math, sys
import torch, torchpt
from torchpt.camera import Camera
from torchpt.config import RenderSettings
from torchpt.geometry.transforms import trs
from torchpt.integrator import PathTracer
from torchpt.options import TracerOptions
from torchpt.scene_builder import SceneBuilder
""" + LAMPS + COMPARE + r"""
scenes = {"cornell": torchpt.load_scene("cornell"), "cornell-spheres": torchpt.load_scene("cornell-spheres"),
          "lamps": lamps()}
for name, sc in scenes.items():
    sc.camera.width = sc.camera.height = 20
    for fixed in (False, True):
        for integrator in ("nee",):
            opts = dict(masked_shadows=True, fixed_shapes=fixed)
            on = RenderSettings(max_depth=4, integrator=integrator, tracer=TracerOptions(fused=True, **opts))
            off = RenderSettings(max_depth=4, integrator=integrator, tracer=TracerOptions(fused=False, **opts))
            assert PathTracer(sc, on)._fused_diffuse is not None, name
            assert PathTracer(sc, off)._fused_diffuse is None
            groups = PathTracer(sc, on).lights.group_prim.shape[0]
            a = torchpt.render(sc, spp=8, seed=5, device="cpu", settings=on)
            b = torchpt.render(sc, spp=8, seed=5, device="cpu", settings=off)
            assert float(b.color.mean()) > 0.01, name
            close = torch.isclose(a.color, b.color, rtol=1e-3, atol=1e-4).all(-1).float().mean()
            print(name, fixed, groups, float(close), float((a.color - b.color).abs().max()))
            # Rounding may send a rare path down another branch, nothing more.
            assert close > 0.99, (name, fixed, float(close))
            assert abs(float(a.color.mean() - b.color.mean())) < 1e-3 * float(b.color.mean()), name
# The Triton surfaces at triangle hits, field by field (uvs and smooth normals included).
from torchpt.geometry.surface import SurfaceEvaluator
sc = lamps()
fast, ref = SurfaceEvaluator(sc, fused=True), SurfaceEvaluator(sc, fused=False)
assert fast.fused_triangles is not None and fast.fused_triangles.backend == "triton"
compare_surfaces(sc, fast, ref, 3000, PathTracer(sc, off))
# A differentiated material keeps the reference: the kernel has no backward.
sc = torchpt.load_scene("cornell")
sc.materials.base_color = sc.materials.base_color.clone().requires_grad_(True)
assert PathTracer(sc, on)._fused_diffuse is None
print("OK")
"""


@needs_triton
def test_the_kernel_renders_the_references_image():
    r = run_interpreted(SCRIPT, timeout=900)
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stdout[-3000:] + r.stderr[-4000:]


def _exec(code: str) -> dict:
    space = {"torch": torch, "SceneBuilder": SceneBuilder, "trs": trs, "Camera": Camera}
    exec(code, space)
    return space


def _lamps():
    return _exec(LAMPS)["lamps"]()


@pytest.mark.skipif(not diffuse_nee.available(), reason="no C compiler for the fused bounce's kernel")
@pytest.mark.parametrize("name", ["cornell", "cornell-spheres", "lamps"])
@pytest.mark.parametrize("tracer", [{}, {"masked_shadows": True}, {"fixed_shapes": True}])
def test_the_c_kernel_renders_the_references_image(name, tracer):
    # The CPU's own loop (compacted shadow rays, their usable mask from the kernel),
    # masked shadows, and the fixed-shape loop (a valid mask per row).
    sc = _lamps() if name == "lamps" else torchpt.load_scene(name)
    sc.camera.width = sc.camera.height = 20
    on = RenderSettings(max_depth=4, tracer=TracerOptions(**tracer))
    off = RenderSettings(max_depth=4, tracer=TracerOptions(fused=False, **tracer))
    fused = PathTracer(sc, on)._fused_diffuse
    assert fused is not None and fused.backend == "c" and PathTracer(sc, off)._fused_diffuse is None
    a = torchpt.render(sc, spp=8, seed=5, device="cpu", settings=on).color
    b = torchpt.render(sc, spp=8, seed=5, device="cpu", settings=off).color
    assert float(b.mean()) > 0.01
    assert torch.isclose(a, b, rtol=1e-3, atol=1e-4).all(-1).float().mean() > 0.99
    assert abs(float(a.mean() - b.mean())) < 1e-3 * float(b.mean())


@pytest.mark.skipif(not triangle_surfaces.available(), reason="no C compiler for the surfaces' kernel")
def test_the_c_surfaces_are_the_references():
    # Field by field at random rays' hits: smooth normals (some tilted past the face,
    # where the face normal must win), uvs, spheres beside the triangles.
    sc = _lamps()
    fast, ref = SurfaceEvaluator(sc), SurfaceEvaluator(sc, fused=False)
    assert fast.fused_triangles is not None and ref.fused_triangles is None
    a, hit = _exec(COMPARE)["compare_surfaces"](sc, fast, ref, 4000, PathTracer(sc, RenderSettings()))
    T = sc.triangles.vertices.shape[0]
    assert (hit.prim >= T).any() and (hit.prim < T).any()
    # Smooth normals are in use: they differ from the face normal somewhere.
    assert (a.shading_normal != a.geo_normal).any(-1).any()
    # A moving mesh keeps the reference (its hits carry the derivative of the intersection).
    sc.triangles.vertices = sc.triangles.vertices.clone().requires_grad_(True)
    assert SurfaceEvaluator(sc).fused_triangles is None


def test_it_stays_off_where_it_does_not_apply():
    # Differentiated materials (the kernels have no backward), an environment light.
    sc = torchpt.load_scene("cornell")
    sc.materials.base_color = sc.materials.base_color.clone().requires_grad_(True)
    assert PathTracer(sc, RenderSettings())._fused_diffuse is None
    env = torchpt.load_scene("cornell")
    env.background = Environment.constant((0.2, 0.3, 0.4))
    assert PathTracer(env, RenderSettings())._fused_diffuse is None
    plain = PathTracer(torchpt.load_scene("cornell"), RenderSettings())._fused_diffuse
    assert (plain is not None) == diffuse_nee.available()  # the C kernel, where it builds
