"""Wide-BVH collapse invariants and the wavefront traversals against the brute-force reference."""

import pytest
import torch

from torchpt.geometry.accel_testing import (camera_rays, check_any_hit, compare_hits, flat_grid, mesh_scene, random_rays,
                                            scene_bounds, soup)
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.bvh import BVHIntersector, TriangleBVH
from torchpt.geometry.bvh_build import build_bvh
from torchpt.geometry.bvh_wide import check_wide_invariants, collapse
from torchpt.geometry.spheres import SphereSet
from torchpt.options import TracerOptions

# (probe, width, dense): the CPU default, the other widths and schedules, and the GPU's
# sync-free leaf tests (run here on the CPU).
TRAVERSALS = [(True, 4, False), (True, 2, False), (False, 8, False), (False, 3, False), (True, 4, True),
              (False, 8, True)]
IDS = [f"{'probe' if p else 'sweep'}-w{w}{'-dense' if dn else ''}" for p, w, dn in TRAVERSALS]


def triangle_bvh(vertices, traversal, watertight=False):
    probe, width, dense = traversal
    return TriangleBVH(vertices, watertight=watertight, options=TracerOptions(bvh_width=width), probe=probe,
                       dense=dense)


def intersector(scene, traversal, watertight=False):
    return BVHIntersector(triangle_bvh(scene.triangles.vertices, traversal, watertight), SphereSet.from_scene(scene))


def check(scene, o, d, traversal, watertight=False):
    ref = BruteForce.from_scene(scene, watertight=watertight).closest_hit(o, d)
    got = intersector(scene, traversal, watertight).closest_hit(o, d)
    r = compare_hits(ref, got)
    assert r["ok"], r
    same = ref.prim == got.prim
    assert torch.equal(ref.bary[same], got.bary[same])
    return ref, got


class TestCollapse:
    @pytest.mark.parametrize("width", [2, 3, 4, 8])
    def test_invariants_bunny(self, bunny, width):
        tb = TriangleBVH(bunny.triangles.vertices)
        wide = collapse(tb.bvh, tb.v, width, check=True)
        assert wide.depth <= tb.bvh.depth + 2  # single-triangle leaves add at most 2 binary levels (max_leaf 4)
        if width > 2:
            assert wide.depth < tb.bvh.depth

    @pytest.mark.parametrize("max_leaf", [1, 4, 8])
    def test_invariants_soup(self, max_leaf):
        v, f = soup(400)
        tri = v[f].float()
        bvh = build_bvh(tri, max_leaf=max_leaf)
        collapse(bvh, tri[bvh.prim_index], 4, check=True)

    def test_coincident_and_flat(self):
        tri = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]]).repeat(40, 1, 1)
        bvh = build_bvh(tri)
        collapse(bvh, tri[bvh.prim_index], 4, check=True)
        v, f = flat_grid()
        tri = v[f].float()
        bvh = build_bvh(tri)
        collapse(bvh, tri[bvh.prim_index], 8, check=True)

    def test_single_triangle(self):
        tri = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
        tb = TriangleBVH(tri)
        wide = collapse(tb.bvh, tb.v, 4, check=True)
        assert wide.num_nodes == 1 and wide.ref[:, 0].tolist() == [-2, -1, -1, -1]
        o, d = torch.tensor([[0.2, 0.2, 1.0], [2.0, 2.0, 1.0]]), torch.tensor([[0.0, 0, -1], [0, 0, -1]])
        t, j, b = tb.query(o, d)
        assert j.tolist() == [0, -1] and float(t[0]) == 1.0 and torch.allclose(b[0], torch.tensor([0.2, 0.2]))

    def test_bad_width(self):
        tri = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
        with pytest.raises(ValueError, match="width"):
            collapse(build_bvh(tri), tri, 1)

    def test_invariant_violation_detected(self, soup_scene):
        tb = TriangleBVH(soup_scene.triangles.vertices)
        wide = collapse(tb.bvh, tb.v, 4)
        wide.box[3 * 4:, 0] = -1.0  # shrink every root slot's max below its contents
        with pytest.raises(AssertionError):
            check_wide_invariants(wide, tb.v)


@pytest.mark.parametrize("traversal", TRAVERSALS, ids=IDS)
class TestWavefrontTraversal:
    def test_bunny(self, bunny, traversal):
        lo, hi = scene_bounds(bunny)
        ref, _ = check(bunny, *random_rays(lo, hi, 1500, seed=2), traversal)
        assert 0 < int(ref.hit.sum()) < 1500
        ref, _ = check(bunny, *camera_rays(lo, hi, 24), traversal)
        assert int(ref.hit.sum()) > 150

    @pytest.mark.parametrize("watertight", [False, True])
    def test_soup(self, soup_scene, traversal, watertight):
        lo, hi = scene_bounds(soup_scene)
        check(soup_scene, *random_rays(lo - 0.2, hi + 0.2, 2000, seed=3), traversal, watertight)
        check(soup_scene, *camera_rays(lo, hi, 32), traversal, watertight)

    def test_float64(self, traversal):
        sc = mesh_scene(*soup(200), dtype=torch.float64)
        lo, hi = scene_bounds(sc)
        _, got = check(sc, *random_rays(lo, hi, 2000, seed=4), traversal)
        assert got.t.dtype == torch.float64

    def test_flat_mesh_and_axis_rays(self, traversal):
        """Zero-thickness boxes; rays along the axes, in the plane (origin on slab planes), grazing it."""
        sc = mesh_scene(*flat_grid())
        o = torch.tensor([[0.3, 0.3, 1.0], [0.5, 0.5, -1], [-1, 0.5, 0.0], [0.25, 0.25, 0.0],
                          [0.125, 0.125, 1.0], [0.5, -1, 0.0], [2.0, 2.0, 1e-7]])
        d = torch.nn.functional.normalize(torch.tensor([[0.0, 0, -1], [0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, -1],
                                                        [0, 1, 0], [-1, -1, 0.0]]), dim=1)
        _, got = check(sc, o, d, traversal)
        assert bool(got.hit[[0, 1, 4]].all())
        lo, hi = scene_bounds(sc)
        check(sc, *random_rays(lo - 0.5, hi + 0.5, 3000, seed=5), traversal)

    def test_any_hit(self, bunny, traversal):
        lo, hi = scene_bounds(bunny)
        o, d = random_rays(lo, hi, 1000, seed=6)
        acc = intersector(bunny, traversal)
        tm = torch.rand(1000, generator=torch.Generator().manual_seed(7)) * float((hi - lo).norm())
        check_any_hit(acc, BruteForce.from_scene(bunny), o, d, tm)
        # Any-hit returns *a* hit inside (0, t_max), no nearer than the closest one.
        t, j, _ = acc.tris.query(o, d, tm, any_hit=True)
        hit = j >= 0
        closest = acc.closest_hit(o, d).t
        assert bool((t[hit] < tm[hit]).all() and (t[hit] >= closest[hit]).all() and torch.isinf(t[~hit]).all())

    def test_closest_within_t_max(self, soup_scene, traversal):
        lo, hi = scene_bounds(soup_scene)
        o, d = random_rays(lo, hi, 1500, seed=8)
        tb = intersector(soup_scene, traversal).tris
        full_t, full_j, _ = tb.query(o, d)
        tm = torch.where(torch.rand(1500, generator=torch.Generator().manual_seed(9)) < 0.5, full_t, full_t * 2)
        t, j, _ = tb.query(o, d, tm.nan_to_num(posinf=10.0))
        hit = j >= 0
        assert torch.equal(hit, torch.isfinite(full_t) & (full_t < tm))  # strictly inside (0, t_max)
        assert torch.equal(t[hit], full_t[hit])

    def test_degenerate_triangles_never_hit(self, traversal):
        v, f = soup(100)
        good = v[f].float()
        p = torch.rand(30, 1, 3, generator=torch.Generator().manual_seed(15))
        line = torch.cat([p, 2 * p, 4 * p], 1)
        point = p.expand(-1, 3, -1)
        tb = triangle_bvh(torch.cat([good, line, point]), traversal)
        o = torch.rand(600, 3, generator=torch.Generator().manual_seed(16)) * 4 - 2
        target = torch.cat([line.reshape(-1, 3), point.reshape(-1, 3)])[torch.arange(600) % 120]
        t, j, b = tb.query(o, torch.nn.functional.normalize(target - o, dim=1))
        assert not bool(torch.isnan(t).any() or torch.isnan(b).any())
        assert not bool((j >= good.shape[0]).any())

    def test_empty_and_chunked(self, soup_scene, traversal):
        acc = intersector(soup_scene, traversal)
        h = acc.closest_hit(torch.zeros(0, 3), torch.zeros(0, 3))
        assert h.t.shape == (0,) and acc.any_hit(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0)).shape == (0,)
        lo, hi = scene_bounds(soup_scene)
        o, d = random_rays(lo, hi, 300, seed=10)
        a = acc.closest_hit(o, d)
        b = BVHIntersector(acc.tris, acc.spheres, chunk=128).closest_hit(o, d)
        assert torch.equal(a.t, b.t) and torch.equal(a.prim, b.prim)


def test_defaults():
    v = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
    tb = TriangleBVH(v)
    assert tb.width == 4 and tb.probe is None and tb.dense is None  # the device decides
    assert TracerOptions().bvh_width_on("cpu") == 4 and TracerOptions().bvh_width_on("cuda:0") == 8
    assert TracerOptions(bvh_width=3).bvh_width_on("cuda") == 3


def test_dense_equals_compacted(bunny):
    """The GPU's masked leaf tests return exactly what the CPU's compacted ones do."""
    v = bunny.triangles.vertices
    lo, hi = scene_bounds(bunny)
    o, d = random_rays(lo, hi, 1500, seed=13)
    tm = torch.rand(1500, generator=torch.Generator().manual_seed(14)) * 0.2
    for probe in (True, False):
        for t_max, any_hit in ((None, False), (tm, True)):
            a = triangle_bvh(v, (probe, 4, False)).query(o, d, t_max, any_hit)
            b = triangle_bvh(v, (probe, 4, True)).query(o, d, t_max, any_hit)
            assert all(torch.equal(x, y) for x, y in zip(a, b))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("traversal", [(None, 8, None), (True, 4, None), (False, 4, False)],
                         ids=["default-w8", "probe-w4", "sweep-w4-compacted"])
def test_cuda_matches_brute(bunny, traversal):
    """On the GPU (the CUDA default first): equal to brute force there, closest and any-hit."""
    sc = bunny.to("cuda")
    lo, hi = scene_bounds(sc)
    for o, d in (random_rays(lo, hi, 20000, seed=19), camera_rays(lo, hi, 128)):
        check(sc, o, d, traversal)
        tm = torch.rand(o.shape[0], device="cuda", generator=torch.Generator("cuda").manual_seed(20)) * 0.3
        check_any_hit(intersector(sc, traversal), BruteForce.from_scene(sc), o, d, tm)
