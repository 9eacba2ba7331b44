"""The float32 checks of scripts/check_accel_cuda.py: the error bound holds for correct
answers and the checks fail on wrong ones (so a green GPU check means something)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchpt.geometry.accel_testing import (camera_rays, compare_float32_any_hits, compare_float32_hits,
                                            float32_hit_bounds, random_rays, scene_bounds)
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.bvh import BVHIntersector
from torchpt.rays import HitBatch

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def hits(bunny):
    lo, hi = scene_bounds(bunny)
    o, d = random_rays(lo, hi, 3000, seed=1)
    o2, d2 = camera_rays(lo, hi, 40)
    o, d = torch.cat([o, o2]), torch.cat([d, d2])
    return o, d, BruteForce.from_scene(bunny).closest_hit(o, d), BVHIntersector.from_scene(bunny).closest_hit(o, d)


def test_the_bound_holds_against_float64(hits, bunny):
    """float32 t of every hit lies within its bound of the same test in float64, and the
    bound is not loose by orders of magnitude (it would then pass anything)."""
    o, d, ref, _ = hits
    V = bunny.triangles.vertices
    b = float32_hit_bounds(o, d, V[ref.prim.clamp_min(0)])
    dev = (ref.t.double() - b["t"]).abs()[ref.hit]
    err = b["t_err"][ref.hit]
    assert int(ref.hit.sum()) > 1000 and bool((dev <= err).all())
    assert float((dev / err).max()) > 0.02  # the bound is within 50x of the worst error seen
    rel = (err / b["t"][ref.hit].abs()).median()
    assert 1e-7 < float(rel) < 1e-5  # a few ulps of t for a typical ray


def test_correct_answers_pass(hits, bunny):
    o, d, ref, got = hits
    r = compare_float32_hits(ref, got, o, d, bunny.triangles.vertices)
    assert r["ok"] and r["hits"] > 1000, r


@pytest.mark.parametrize("wrong", ["t_too_far", "other_triangle", "missed", "phantom_hit"])
def test_wrong_answers_fail(hits, bunny, wrong):
    o, d, ref, got = hits
    V = bunny.triangles.vertices
    rows = torch.nonzero(got.hit)[:3, 0]
    t, prim = got.t.clone(), got.prim.clone()
    if wrong == "t_too_far":  # 20 ulps: beyond the bound of a well-conditioned hit
        t[rows] = t[rows] * (1 + 20 * 2.0 ** -24)
    elif wrong == "other_triangle":
        prim[rows] = (prim[rows] + len(V) // 2) % len(V)
    elif wrong == "missed":
        t[rows], prim[rows] = float("inf"), -1
    else:
        miss = torch.nonzero(~got.hit)[:3, 0]
        t[miss], prim[miss] = 1.0, 0
    r = compare_float32_hits(ref, HitBatch(t=t, prim=prim, bary=got.bary), o, d, V)
    assert not r["ok"], r


def test_any_hit_check_fails_on_a_wrong_answer(hits, bunny):
    o, d, ref, got = hits
    V = bunny.triangles.vertices
    t_max = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(2)) * 0.2
    a = BVHIntersector.from_scene(bunny).any_hit(o, d, t_max)
    assert compare_float32_any_hits(a, a.clone(), ref, got, o, d, t_max, V)["ok"]
    wrong = a.clone()
    flip = torch.nonzero(a)[:2, 0]
    wrong[flip] = False
    assert not compare_float32_any_hits(a, wrong, ref, got, o, d, t_max, V)["ok"]


@pytest.mark.slow
def test_check_script_runs_in_the_interpreter():
    """scripts/check_accel_cuda.py end to end on the CPU (Triton's interpreter, tiny sizes)."""
    pytest.importorskip("triton")
    env = dict(os.environ, TRITON_INTERPRET="1", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "check_accel_cuda.py"), "--device", "cpu",
                        "--meshes", "bunny.obj", "--rays", "64", "--res", "6", "--brute", "32", "--copies", "2"],
                       env=env, capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0 and r.stdout.strip().endswith("PASS"), r.stdout[-3000:] + r.stderr[-3000:]
