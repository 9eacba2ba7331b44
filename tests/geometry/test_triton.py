"""Triton traversal against the torch BVH, on CPU through ``TRITON_INTERPRET=1``.

The interpreter must be switched on before triton compiles anything, so the check runs
in a fresh subprocess. Skipped when triton is absent; on a GPU the accelerator check
runs the same comparisons compiled.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("triton")
ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import sys
SUB, NR, RES = [int(x) for x in sys.argv[1:4]]
import torch, trimesh, numpy as np
from torchpt.geometry.accel_testing import mesh_scene, random_rays, camera_rays, scene_bounds, compare_hits
from torchpt.geometry.bvh import BVHIntersector
from torchpt.geometry.bvh_triton import TritonBVHIntersector
from torchpt.triton_warmup import interpreted
from torchpt.geometry.intersect import make_intersector
from torchpt.geometry.queries import add_unoccluded, add_unoccluded_by_mask
from torchpt.geometry.transforms import trs
from torchpt.scene_builder import SceneBuilder
torch.set_num_threads(1)
m = trimesh.creation.icosphere(SUB)
b = SceneBuilder(); mat = b.add_material("diffuse", color=0.5)
b.add_mesh(torch.tensor(m.vertices), torch.tensor(m.faces), None, mat)
b.add_mesh(torch.tensor(m.vertices) * 0.3 + 0.6, torch.tensor(m.faces), None, mat)
b.add_sphere(trs((0, 0, 1.5), (0, 0, 0), (0.5, 0.5, 0.5)), mat)
sc = b.build().to("cpu")
lo, hi = scene_bounds(sc)
assert interpreted() and isinstance(make_intersector(sc, "triton"), TritonBVHIntersector)  # Triton's own knob
for o, d in [random_rays(lo - 0.5, hi + 0.5, NR, seed=1), camera_rays(lo, hi, RES)]:
    ref = BVHIntersector.from_scene(sc).closest_hit(o, d)
    got = TritonBVHIntersector.from_scene(sc).closest_hit(o, d)
    r = compare_hits(ref, got)
    assert r["ok"] and r["id_diff"] == 0, r
    assert torch.allclose(ref.bary, got.bary, atol=1e-5)
    tm = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(2)) * 3
    assert torch.equal(BVHIntersector.from_scene(sc).any_hit(o, d, tm), TritonBVHIntersector.from_scene(sc).any_hit(o, d, tm))
    # The fused shadow kernel (triangles, then the sphere, then atomic adds) against the
    # reference: any-hit of the torch BVH, then index_add. Rows with t_max 0 trace nothing.
    n = o.shape[0]
    g = torch.Generator().manual_seed(3)
    tm = torch.where(torch.rand(n, generator=g) < 0.2, 0.0, tm)
    path = torch.randint(0, 7, (n,), generator=g)
    contrib = torch.rand(n, 3, generator=g)
    start = torch.rand(7, 3, generator=g)
    ref = add_unoccluded_by_mask(BVHIntersector.from_scene(sc), o, d, tm, path, contrib, start)
    tri = TritonBVHIntersector.from_scene(sc)
    assert tri.spheres is not None
    got = add_unoccluded(tri, o, d, tm, path, contrib, start.clone())
    assert torch.allclose(got, ref, rtol=1e-5, atol=1e-5), (got - ref).abs().max()
    chunked = add_unoccluded(TritonBVHIntersector.from_scene(sc, chunk=16), o, d, tm, path, contrib, start.clone())
    assert torch.allclose(chunked, ref, rtol=1e-5, atol=1e-5)  # launches of 16 rows, adding up
    assert not torch.allclose(ref, start)  # some rays got through: the comparison says something
    blocked = BVHIntersector.from_scene(sc).any_hit(o, d, tm) | (tm <= 0)
    assert 0 < int(blocked.sum()) < n  # ... and some were blocked
    # Rays at the sphere (radius 0.25 at z = 1.5) from 1 above it, clear of the meshes:
    # blocked when t_max reaches past its near surface at 0.75, not before.
    u = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    u[:, 2] = u[:, 2].abs() + 0.5
    u = torch.nn.functional.normalize(u, dim=1)
    os_, ts = torch.tensor([0.0, 0.0, 1.5]) + u, torch.where(torch.arange(n) % 2 == 0, 0.8, 0.7)
    got = add_unoccluded(tri, os_, -u, ts, path, contrib, start.clone())
    want = start.index_add(0, path, torch.where((ts > 0.75)[:, None], 0.0, contrib))
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-5), (got - want).abs().max()
    # With gradients wanted, the same numbers through the differentiable route.
    c = contrib.clone().requires_grad_()
    diff = add_unoccluded(tri, o, d, tm, path, c, start.clone())
    assert diff.requires_grad and torch.allclose(diff, ref, rtol=1e-5, atol=1e-5)
print("TRITON-INTERPRET-OK")
"""


def _run(sub, n_rays, res):
    env = dict(os.environ, TRITON_INTERPRET="1", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(sub), str(n_rays), str(res)], env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "TRITON-INTERPRET-OK" in r.stdout, r.stdout[-2000:] + r.stderr[-4000:]


def test_triton_interpreter_tiny():
    _run(1, 64, 6)


@pytest.mark.slow
def test_triton_interpreter_matches_torch():
    _run(2, 200, 12)
