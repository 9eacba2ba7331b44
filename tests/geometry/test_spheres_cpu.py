"""The sphere tests in C on the CPU against the torch reference, closed forms and float64."""

import pytest
import torch

from torchpt.geometry import spheres
from torchpt.geometry.accel_testing import random_rays
from torchpt.geometry.spheres import MIN_RAYS_PER_THREAD, SphereSet, spheres_closest, spheres_occluded
from torchpt.geometry.transforms import trs
from tests.no_compiler import run_python

pytestmark = pytest.mark.skipif(not spheres.available(), reason="no C compiler for the sphere tests")


def _ellipsoids(dtype=torch.float32) -> SphereSet:
    """Three overlapping, rotated, unequally scaled spheres."""
    m = torch.stack([torch.linalg.inv(trs((k - 1.0, 0.3 * k, 0.1 * k), (10.0 * k, 20.0, 5.0 * k),
                                          (0.8 + 0.2 * k, 0.6, 1.1))) for k in range(3)])
    return SphereSet(m[:, :3, :].to(dtype))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_c_tests_match_the_torch_reference(dtype):
    sph = _ellipsoids(dtype)
    o, d = random_rays(torch.tensor([-1.5, -1, -1], dtype=dtype), torch.tensor([1.5, 1, 1], dtype=dtype), 40000,
                       seed=3)
    t_max = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(4), dtype=dtype) * 5
    t, idx = sph.closest(o, d)
    ref_t, ref_idx = spheres_closest(sph.A, sph.b, o, d)
    hit = idx >= 0
    assert 0.1 < float(hit.float().mean()) < 0.9 and len(set(idx[hit].tolist())) == 3
    assert torch.equal(idx, ref_idx) and torch.equal(torch.isinf(t), ~hit)
    rel = ((t - ref_t).abs() / ref_t)[hit]
    # Rounding apart (the reference maps rays with a matmul): ~1 ulp typically, more for
    # grazing rays, whose t is ill-conditioned (accuracy against float64: the next test).
    tol = 1e-5 if dtype == torch.float32 else 1e-13
    assert float(rel.quantile(0.5)) <= tol / 50 and float(rel.quantile(0.99)) <= tol and float(rel.max()) <= 100 * tol
    near = (ref_t - t_max).abs() > 1e-4 * t_max  # a hit within rounding of t_max may go either way
    assert torch.equal(sph.occluded(o, d, t_max)[near], spheres_occluded(sph.A, sph.b, o, d, t_max)[near])


def test_float32_is_as_close_to_float64_as_the_reference():
    o, d = random_rays(torch.tensor([-3.0, -2, -2]), torch.tensor([3.0, 2, 2]), 40000, seed=5)
    t32, _ = _ellipsoids().closest(o, d)
    t64, _ = _ellipsoids(torch.float64).closest(o.double(), d.double())
    ref32, _ = spheres_closest(_ellipsoids().A, _ellipsoids().b, o, d)
    ok = torch.isfinite(t64) & torch.isfinite(t32) & torch.isfinite(ref32)
    err_c = ((t32.double() - t64).abs() / t64)[ok]
    err_ref = ((ref32.double() - t64).abs() / t64)[ok]
    assert float(err_c.quantile(0.99)) <= 2 * float(err_ref.quantile(0.99)) + 1e-7
    assert float(err_c.max()) <= 2 * float(err_ref.max()) + 1e-6


def test_closed_forms_inside_ties_misses_and_strict_shadows():
    # The unit sphere (radius 1, A = I / 2) twice: a tie goes to the lower index.
    a = torch.eye(3).repeat(2, 1, 1) * 0.5
    sph = SphereSet(torch.cat([a, torch.zeros(2, 3, 1)], 2))
    o = torch.tensor([[0.0, 0, -3], [0, 0, 0], [0, 2, -3], [0, 0, 3]])
    d = torch.tensor([[0.0, 0, 1], [1, 0, 0], [0, 0, 1], [0, 0, 1]])
    t, idx = sph.closest(o, d)
    assert t.tolist() == [2.0, 1.0, float("inf"), float("inf")]  # front, exit from inside, miss, behind
    assert idx.tolist() == [0, 0, -1, -1]
    assert sph.occluded(o[:1].expand(3, 3), d[:1].expand(3, 3), torch.tensor([2.0, 2.0001, 1.0])).tolist() == [
        False, True, False]


def test_the_cpu_runs_the_c_tests_not_tensor_ops():
    # The comparisons above would pass if the C path were never taken: check that the
    # tests of a CPU batch issue none of the reference's per-ray tensor operations.
    sph = _ellipsoids()
    o, d = random_rays(torch.tensor([-1.5, -1, -1]), torch.tensor([1.5, 1, 1]), 1000, seed=9)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        sph.closest(o, d)
        sph.occluded(o, d, torch.ones(1000))
    names = {e.name for e in prof.events()}
    assert not names & {"aten::sqrt", "aten::mm", "aten::matmul", "aten::min", "aten::minimum"}, names
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        spheres_closest(sph.A, sph.b, o, d)
    assert "aten::sqrt" in {e.name for e in prof.events()}  # the check sees the reference's ops


def test_threaded_tests_equal_one_thread():
    sph = _ellipsoids()
    o, d = random_rays(torch.tensor([-3.0, -2, -2]), torch.tensor([3.0, 2, 2]), 3 * MIN_RAYS_PER_THREAD + 5, seed=6)
    t_max = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(7)) * 5
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = (*sph.closest(o, d), sph.occluded(o, d, t_max))
        torch.set_num_threads(3)
        split = (*sph.closest(o, d), sph.occluded(o, d, t_max))
    finally:
        torch.set_num_threads(before)
    assert all(torch.equal(a, b) for a, b in zip(one, split))


def test_inputs_that_need_a_gradient_go_through_torch():
    sph = _ellipsoids()
    o, d = random_rays(torch.tensor([-3.0, -2, -2]), torch.tensor([3.0, 2, 2]), 64, seed=8)
    o.requires_grad_(True)
    t, _ = sph.closest(o, d)
    assert t.grad_fn is not None


def test_without_a_compiler_the_torch_tests_run(tmp_path):
    code = ("import torch\n"
            "from torchpt.geometry.spheres import SphereSet, spheres_closest\n"
            "a = torch.eye(3).repeat(1, 1, 1) * 0.5; s = SphereSet(torch.cat([a, torch.zeros(1, 3, 1)], 2))\n"
            "o = torch.tensor([[0.0, 0, -3]]).repeat(50, 1); d = torch.tensor([[0.0, 0, 1]]).repeat(50, 1)\n"
            "print(s.closest(o, d)[0].unique().tolist(), s.occluded(o, d, torch.full((50,), 2.5)).all().item())\n")
    lines, stderr = run_python(code, tmp_path)
    assert lines == ["[2.0] True"]
    assert stderr.count("sphere tests' C kernel library is unavailable") == 1, stderr
