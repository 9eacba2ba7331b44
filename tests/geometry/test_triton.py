"""Triton traversal against the torch BVH, on CPU through ``TRITON_INTERPRET=1``.

The interpreter must be switched on before triton compiles anything, so the check runs
in a fresh subprocess. Skipped when triton is absent; the CUDA check is
``scripts/check_accel_cuda.py``.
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
from torchpt.geometry.transforms import trs
from torchpt.scene import SceneBuilder
torch.set_num_threads(1)
m = trimesh.creation.icosphere(SUB)
b = SceneBuilder(); mat = b.add_material("diffuse", color=0.5)
b.add_mesh(torch.tensor(m.vertices), torch.tensor(m.faces), None, mat)
b.add_mesh(torch.tensor(m.vertices) * 0.3 + 0.6, torch.tensor(m.faces), None, mat)
b.add_sphere(trs((0, 0, 1.5), (0, 0, 0), (0.5, 0.5, 0.5)), mat)
sc = b.build().to("cpu")
lo, hi = scene_bounds(sc)
for o, d in [random_rays(lo - 0.5, hi + 0.5, NR, seed=1), camera_rays(lo, hi, RES)]:
    ref = BVHIntersector(sc).closest_hit(o, d)
    got = TritonBVHIntersector(sc).closest_hit(o, d)
    r = compare_hits(ref, got)
    assert r["ok"] and r["id_diff"] == 0, r
    assert torch.allclose(ref.bary, got.bary, atol=1e-5)
    tm = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(2)) * 3
    assert torch.equal(BVHIntersector(sc).any_hit(o, d, tm), TritonBVHIntersector(sc).any_hit(o, d, tm))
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
