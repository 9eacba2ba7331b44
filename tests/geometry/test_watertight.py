"""Watertightness: rays aimed exactly at shared edges and vertices of a closed mesh never leak.

A closed icosphere is shot from outside at points on its edges (and at its vertices);
every such ray must hit it. The Woop–Benthin–Wald test guarantees this; Möller–Trumbore
does not, and its leak count is reported (not asserted).
"""

import numpy as np
import pytest
import torch

from torchpt.geometry import kernels
from torchpt.geometry.accel_testing import compare_hits, mesh_scene
from torchpt.geometry.bvh import BVHIntersector
from torchpt.geometry.brute import BruteForce


def edge_rays(mesh, n, seed=0, dtype=torch.float32):
    """n rays from outside the unit ball at points of edges (3/4 of them) and vertices (1/4)."""
    rng = np.random.default_rng(seed)
    v = torch.tensor(np.asarray(mesh.vertices), dtype=torch.float64)
    e = torch.tensor(np.asarray(mesh.edges_unique), dtype=torch.int64)
    n_v = n // 4
    pick = torch.from_numpy(rng.integers(0, e.shape[0], n - n_v))
    u = torch.from_numpy(rng.random(n - n_v))[:, None]
    on_edge = (1 - u) * v[e[pick, 0]] + u * v[e[pick, 1]]
    on_vertex = v[torch.from_numpy(rng.integers(0, v.shape[0], n_v))]
    p = torch.cat([on_edge, on_vertex]).to(dtype)
    jitter = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((n, 3))), dim=1)
    o = (torch.nn.functional.normalize(p.double(), dim=1) * torch.from_numpy(2 + rng.random((n, 1)))
         + 0.3 * jitter).to(dtype)  # |o| > 1.7: outside the mesh, the target well inside the view
    d = torch.nn.functional.normalize(p - o, dim=1)
    return o, d, (p - o).norm(dim=1)


def leaks(acc, o, d, dist, chunk=1 << 17):
    """Rays that miss, or slip through the near side and hit beyond the aimed-at point."""
    n = 0
    for i in range(0, o.shape[0], chunk):
        h = acc.closest_hit(o[i:i + chunk], d[i:i + chunk])
        assert not bool(torch.isnan(h.t).any())
        n += int((~h.hit | (h.t > dist[i:i + chunk] * (1 + 1e-4))).sum())
    return n


@pytest.fixture(scope="module")
def sphere():
    trimesh = pytest.importorskip("trimesh")
    m = trimesh.creation.icosphere(subdivisions=3)
    return m, mesh_scene(np.asarray(m.vertices), np.asarray(m.faces))


def _run(sphere, n, capsys):
    mesh, sc = sphere
    o, d, dist = edge_rays(mesh, n)
    wt = leaks(BVHIntersector.from_scene(sc, watertight=True), o, d, dist)
    mt = leaks(BVHIntersector.from_scene(sc, watertight=False), o, d, dist)
    with capsys.disabled():
        print(f"\n[watertight] {n} edge/vertex rays on a {len(mesh.faces)}-triangle icosphere: "
              f"watertight leaks {wt}, Moller-Trumbore leaks {mt}")
    assert wt == 0


def test_watertight_1e5(sphere, capsys):
    _run(sphere, 100_000, capsys)


@pytest.mark.slow
def test_watertight_1e6(sphere, capsys):
    _run(sphere, 1_000_000, capsys)


def test_brute_force_watertight_agrees(sphere):
    mesh, sc = sphere
    o, d, dist = edge_rays(mesh, 1000, seed=1)
    a = BruteForce.from_scene(sc, watertight=True).closest_hit(o, d)
    b = BVHIntersector.from_scene(sc, watertight=True).closest_hit(o, d)
    assert bool(a.hit.all())
    r = compare_hits(a, b)
    assert r["ok"], r


class TestKernel:
    def test_closed_form(self):
        p0, p1, p2 = torch.tensor([[0.0, 0, 0]]), torch.tensor([[1.0, 0, 0]]), torch.tensor([[0.0, 1, 0]])
        o = torch.tensor([[0.25, 0.5, 2.0], [0.25, 0.5, -2.0], [0.8, 0.8, 1.0], [0.2, 0.2, 1.0]])
        d = torch.tensor([[0.0, 0, -1], [0, 0, 1], [0, 0, -1], [0, 0, 1]])
        t, b1, b2 = kernels.ray_triangle_watertight(o, d, p0, p1, p2)
        assert torch.allclose(t[:2], torch.tensor([2.0, 2.0])) and torch.isinf(t[2:]).all()
        assert torch.allclose(b1[:2], torch.tensor([0.25, 0.25])) and torch.allclose(b2[:2], torch.tensor([0.5, 0.5]))

    def test_matches_moller_trumbore_off_edges(self):
        g = torch.Generator().manual_seed(0)
        v = torch.randn(5000, 3, 3, generator=g)
        o = torch.randn(5000, 3, generator=g) * 3
        d = torch.nn.functional.normalize(v.mean(1) + 0.3 * torch.randn(5000, 3, generator=g) - o, dim=1)
        t1, u1, v1 = kernels.ray_triangle(o, d, v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        t2, u2, v2 = kernels.ray_triangle_watertight(o, d, v[:, 0], v[:, 1], v[:, 2])
        # Away from edges (all barycentrics > 1e-3) the two agree.
        clear = torch.isfinite(t1) & (u1 > 1e-3) & (v1 > 1e-3) & (1 - u1 - v1 > 1e-3)
        assert int(clear.sum()) > 500
        assert torch.isfinite(t2[clear]).all()
        assert torch.allclose(t1[clear], t2[clear], rtol=1e-4)
        assert torch.allclose(u1[clear], u2[clear], atol=1e-4) and torch.allclose(v1[clear], v2[clear], atol=1e-4)

    def test_degenerate_never_nan(self):
        z = torch.zeros(1, 3)
        p = torch.tensor([[1.0, 1, 1]])
        o = torch.tensor([[0.5, 0.5, -1.0], [0, 0, -1], [0.5, 0.5, 0.5]])
        d = torch.tensor([[0.0, 0, 1], [0, 0, 1], [1.0, 0, 0]])
        for tri in [(z, z, z), (z, p, 2 * p), (z, p, p)]:  # a point, a line, a repeated corner
            t, b1, b2 = kernels.ray_triangle_watertight(o, d, *tri)
            assert torch.isinf(t).all() and not torch.isnan(b1).any() and not torch.isnan(b2).any()
