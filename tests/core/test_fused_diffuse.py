"""The fused diffuse bounce (torchpt/fused/diffuse_nee.py) against the torch reference:
the same random numbers give the same image to float rounding, on the compacting and
the fixed-shape loop, with one or several lights, culled groups or single faces, and
smooth shading normals. Through Triton's CPU interpreter in a fresh process; on a GPU
the CUDA tests render the same scenes with the kernel against the CPU."""

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings
from torchpt.integrator import PathTracer
from torchpt.options import TracerOptions
from tests.triton_interpreter import needs_triton, run_interpreted

SCRIPT = r"""
import math, sys
import torch, torchpt
from torchpt.camera import Camera
from torchpt.config import RenderSettings
from torchpt.geometry.transforms import trs
from torchpt.integrator import PathTracer
from torchpt.options import TracerOptions
from torchpt.scene_builder import SceneBuilder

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
    b.add_mesh(v, torch.tensor(f), None, white, normals=nrm)
    b.add_sphere(trs((1, 2, 0), (0, 0, 0), (2, 2, 2)), white)
    b.camera = Camera(eye=(0, 5, 10.5), lookat=(0, 3, 0), up=(0, 1, 0), fov_y=80, width=20, height=20)
    b.max_depth = 4
    return b.build()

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


def test_it_stays_off_where_it_does_not_apply():
    # The CPU without the interpreter (asked for or not).
    sc = torchpt.load_scene("cornell")
    on = RenderSettings(tracer=TracerOptions(masked_shadows=True, fused=True))
    assert PathTracer(sc, on)._fused_diffuse is None  # no interpreter in this process
    assert PathTracer(sc, RenderSettings())._fused_diffuse is None
