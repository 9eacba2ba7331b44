"""BVH build invariants and torch traversal against the brute-force reference."""

import pytest
import torch

from torchpt.errors import TorchptError

from torchpt.geometry.accel_testing import (camera_rays, check_any_hit, compare_hits, flat_grid, mesh_scene, random_rays,
                                            scene_bounds, soup)
from torchpt.geometry.bvh import BVHIntersector
from torchpt.geometry.bvh_build import build_bvh, check_invariants
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.intersect import make_intersector, resolve_accel
from torchpt.geometry.transforms import trs
from torchpt.scene_builder import SceneBuilder


class TestBuild:
    @pytest.mark.parametrize("max_leaf,bins,all_axes", [(4, 16, False), (8, 32, True), (1, 4, False)])
    def test_invariants_soup(self, max_leaf, bins, all_axes):
        v, f = soup(500)
        tri = v[f].float()
        bvh = build_bvh(tri, bins=bins, max_leaf=max_leaf, all_axes=all_axes)
        check_invariants(bvh, tri)
        assert int(bvh.leaf_count.max()) <= max_leaf

    def test_invariants_bunny(self, bunny):
        tri = bunny.triangles.vertices
        bvh = build_bvh(tri, check=True)
        assert bvh.depth < 40
        # SAH is far below a single leaf's (the triangle count).
        assert bvh.sah_cost() < 0.02 * tri.shape[0]

    def test_single_triangle(self):
        tri = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
        bvh = build_bvh(tri, check=True)
        assert bvh.num_nodes == 1 and int(bvh.leaf_count[0]) == 1

    def test_coincident_centroids(self):
        # 40 copies of one triangle: no plane separates them; middle splits keep leaves small.
        tri = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]]).repeat(40, 1, 1)
        bvh = build_bvh(tri, max_leaf=4, check=True)
        assert int(bvh.leaf_count.max()) <= 4

    def test_flat_mesh(self):
        v, f = flat_grid()
        tri = v[f].float()
        bvh = build_bvh(tri, check=True)
        assert bool((bvh.node_max[:, 2] == bvh.node_min[:, 2]).all())  # zero-extent boxes
        assert torch.isfinite(torch.tensor(bvh.sah_cost()))

    def test_empty_raises(self):
        with pytest.raises(ValueError):
            build_bvh(torch.zeros(0, 3, 3))

    def test_boxes_carry_no_gradient(self):
        v, f = soup(50)
        tri = v[f].float().requires_grad_(True)
        bvh = build_bvh(tri)
        assert not bvh.node_min.requires_grad and not bvh.node_max.requires_grad

    @pytest.mark.cuda
    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    @pytest.mark.parametrize("n", [300, 5000])
    def test_cuda_builds_small_trees_on_the_cpu_and_large_ones_on_the_gpu(self, n):
        from torchpt.geometry.bvh_build import CPU_BUILD_MAX_TRIANGLES
        v, f = soup(n)
        tri = v[f].float()
        assert (tri.shape[0] <= CPU_BUILD_MAX_TRIANGLES) == (n == 300)
        bvh = build_bvh(tri.cuda(), check=True)
        assert bvh.left.device.type == "cuda" and bvh.prim_index.device.type == "cuda"
        if n == 300:  # the CPU's tree, moved
            cpu = build_bvh(tri)
            assert all(torch.equal(getattr(bvh, k).cpu(), getattr(cpu, k)) for k in
                       ("node_min", "node_max", "left", "leaf_start", "leaf_count", "prim_index"))


def _check(scene, o, d, watertight=False):
    ref = BruteForce.from_scene(scene, watertight=watertight).closest_hit(o, d)
    got = BVHIntersector.from_scene(scene, watertight=watertight).closest_hit(o, d)
    r = compare_hits(ref, got)
    assert r["ok"], r
    assert torch.equal(ref.bary[ref.prim == got.prim], got.bary[ref.prim == got.prim]) or \
        torch.allclose(ref.bary, got.bary, atol=1e-5)
    return ref, got


class TestTraversal:
    def test_bunny_random(self, bunny):
        lo, hi = scene_bounds(bunny)
        ref, _ = _check(bunny, *random_rays(lo, hi, 1000, seed=2))
        assert 0 < int(ref.hit.sum()) < 1500

    def test_bunny_camera(self, bunny):
        lo, hi = scene_bounds(bunny)
        ref, _ = _check(bunny, *camera_rays(lo, hi, 24))
        assert int(ref.hit.sum()) > 150  # the bunny fills the frame

    @pytest.mark.parametrize("watertight", [False, True])
    def test_soup(self, soup_scene, watertight):
        lo, hi = scene_bounds(soup_scene)
        _check(soup_scene, *random_rays(lo - 0.2, hi + 0.2, 2000, seed=3), watertight=watertight)
        _check(soup_scene, *camera_rays(lo, hi, 32), watertight=watertight)

    def test_float64(self):
        sc = mesh_scene(*soup(200), dtype=torch.float64)
        lo, hi = scene_bounds(sc)
        o, d = random_rays(lo, hi, 2000, seed=4)
        _check(sc, o, d)

    def test_flat_mesh_and_axis_rays(self):
        """Zero-thickness boxes; rays along the axes, in the plane, and grazing it: no NaN."""
        sc = mesh_scene(*flat_grid())
        o = torch.tensor([[0.3, 0.3, 1.0], [0.5, 0.5, -1], [-1, 0.5, 0.0], [0.25, 0.25, 0.0],
                          [0.125, 0.125, 1.0], [0.5, -1, 0.0], [2.0, 2.0, 1e-7]])
        d = torch.tensor([[0.0, 0, -1], [0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, -1], [0, 1, 0], [-1, -1, 0.0]])
        d = torch.nn.functional.normalize(d, dim=1)
        ref, got = _check(sc, o, d)
        assert bool(got.hit[[0, 1, 4]].all())
        lo, hi = scene_bounds(sc)
        _check(sc, *random_rays(lo - 0.5, hi + 0.5, 3000, seed=5))

    @pytest.mark.parametrize("watertight", [False, True])
    def test_degenerate_triangles_never_hit(self, watertight):
        """Zero-area triangles (bypassing SceneBuilder, which drops them) build and never hit."""
        from torchpt.geometry.bvh import TriangleBVH
        v, f = soup(100)
        good = v[f].float()
        p = torch.rand(30, 1, 3, generator=torch.Generator().manual_seed(15))
        # Exactly collinear corners (powers of two scale exactly; 3 * p would round into a
        # genuine, if thin, sliver that may rightly be hit).
        line = torch.cat([p, 2 * p, 4 * p], 1)
        point = p.expand(-1, 3, -1)  # all three corners equal
        tri = torch.cat([good, line, point])
        tb = TriangleBVH(tri, watertight=watertight)
        check_invariants(tb.bvh, tri)
        # Rays aimed straight at the degenerate triangles' corners.
        o = torch.rand(600, 3, generator=torch.Generator().manual_seed(16)) * 4 - 2
        target = torch.cat([line.reshape(-1, 3), point.reshape(-1, 3)])[torch.arange(600) % 120]
        d = torch.nn.functional.normalize(target - o, dim=1)
        t, j, b = tb.query(o, d)
        assert not bool(torch.isnan(t).any() or torch.isnan(b).any())
        assert not bool((j >= good.shape[0]).any())

    def test_closest_vs_any(self, bunny):
        lo, hi = scene_bounds(bunny)
        o, d = random_rays(lo, hi, 800, seed=6)
        tm = torch.rand(800, generator=torch.Generator().manual_seed(7)) * float((hi - lo).norm())
        check_any_hit(BVHIntersector.from_scene(bunny), BruteForce.from_scene(bunny), o, d, tm)

    def test_spheres_and_triangles(self):
        b = SceneBuilder()
        m = b.add_material("diffuse", color=0.5)
        v, f = soup(150)
        b.add_mesh(v, f, None, m)
        b.add_sphere(trs((0.5, 0.5, 0.5), (0, 0, 0), (0.4, 0.4, 0.4)), m)
        b.add_sphere(trs((0.1, 0.9, 0.2), (0, 0, 0), (0.3, 0.3, 0.3)), m)
        sc = b.build().to("cpu")
        lo, hi = scene_bounds(sc)
        o, d = random_rays(lo - 0.3, hi + 0.3, 1500, seed=8)
        ref, got = _check(sc, o, d)
        assert bool((got.prim >= sc.triangles.vertices.shape[0]).any())  # some sphere hits
        tm = torch.rand(1500, generator=torch.Generator().manual_seed(9)) * 2
        assert torch.equal(BVHIntersector.from_scene(sc).any_hit(o, d, tm), BruteForce.from_scene(sc).any_hit(o, d, tm))

    def test_empty_batch(self, soup_scene):
        acc = BVHIntersector.from_scene(soup_scene)
        h = acc.closest_hit(torch.zeros(0, 3), torch.zeros(0, 3))
        assert h.t.shape == (0,) and acc.any_hit(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0)).shape == (0,)

    def test_chunked(self, soup_scene):
        lo, hi = scene_bounds(soup_scene)
        o, d = random_rays(lo, hi, 300, seed=10)
        a = BVHIntersector.from_scene(soup_scene).closest_hit(o, d)
        b = BVHIntersector.from_scene(soup_scene, chunk=128).closest_hit(o, d)
        assert torch.equal(a.t, b.t) and torch.equal(a.prim, b.prim)
        # A triangle set with a mask-only any-hit (the Triton kernel's occluded) is
        # chunked the same way.
        tm = torch.rand(300, generator=torch.Generator().manual_seed(3)) * (hi - lo).norm()
        chunked = BVHIntersector.from_scene(soup_scene, chunk=128)
        tris = chunked.tris
        calls = []

        class MaskOnly:
            num_triangles = tris.num_triangles

            def query(self, *args):
                return tris.query(*args)

            def occluded(self, o_, d_, t_):
                calls.append(o_.shape[0])
                return tris.query(o_, d_, t_, True)[1] >= 0

        chunked = BVHIntersector(MaskOnly(), chunked.spheres, chunk=128)
        assert torch.equal(chunked.any_hit(o, d, tm), BVHIntersector.from_scene(soup_scene).any_hit(o, d, tm))
        assert calls == [128, 128, 44]


class TestSelection:
    def test_auto(self, soup_scene):
        from torchpt.geometry import embree
        assert resolve_accel("auto", 10, "cpu") == "brute"
        assert resolve_accel("auto", 1000, "cpu") == ("embree" if embree.available() else "torch")
        assert resolve_accel("torch", 10, "cpu") == "torch"
        # Embree and Triton trace in float32: float64 scenes go to the torch BVH.
        assert resolve_accel("auto", 1000, "cpu", torch.float64) == "torch"
        with pytest.raises(TorchptError, match="float32"):
            resolve_accel("embree", 1000, "cpu", torch.float64)
        assert isinstance(make_intersector(soup_scene, "torch"), BVHIntersector)
        assert isinstance(make_intersector(soup_scene, "brute"), BruteForce)

    def test_unknown(self, soup_scene):
        from torchpt.errors import ConfigError
        with pytest.raises(ConfigError, match="known"):
            make_intersector(soup_scene, "kdtree")


@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
@pytest.mark.parametrize("watertight", [False, True])
def test_compiled_dense_brute_force_equals_the_culled_one(watertight):
    # compile: true tests scenes of few triangles densely in one compiled graph; it must
    # give the per-object culled reference's hits (ties aside) and the same any-hit answers.
    from torchpt.geometry.brute import DENSE_MAX_TRIANGLES
    v, f = soup(n=40, seed=3)
    b = SceneBuilder("few")
    m = b.add_material("diffuse", color=0.5)
    b.add_mesh(torch.as_tensor(v), torch.as_tensor(f[:20]), None, m)
    b.add_mesh(torch.as_tensor(v), torch.as_tensor(f[20:]), None, m)
    b.add_sphere(trs((0.2, 0.1, 0.3), (0, 0, 0), (0.3, 0.3, 0.3)), m)
    scene = b.build()
    assert len(scene.triangles) <= DENSE_MAX_TRIANGLES
    ref = BruteForce.from_scene(scene, watertight=watertight)
    dense = BruteForce.from_scene(scene, watertight=watertight, compiled=True)
    assert dense.dense and not ref.dense
    lo, hi = scene_bounds(scene)
    o, d = random_rays(lo, hi, 4096, seed=5)
    # fused arithmetic may round differently (measured 2.7e-6 relative on the CPU)
    cmp = compare_hits(ref.closest_hit(o, d), dense.closest_hit(o, d), rtol=1e-5)
    assert cmp["ok"] and cmp["hits"] > 500, cmp
    t_max = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(1)) * (hi - lo).norm()
    assert torch.equal(ref.any_hit(o, d, t_max), dense.any_hit(o, d, t_max))


# The compiled torch BVH is a GPU path (CPUs trace with Embree), which the GPU's
# check_accel_cuda.py also checks; with empty compile caches its first case here costs
# ~27 s on 2 cores, so the test waits for -m slow.
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
@pytest.mark.parametrize("probe,dense", [(True, False), (False, False), (False, True)])
def test_compiled_slab_and_triangle_tests_give_the_same_hits(soup_scene, probe, dense):
    # compile: true fuses each step's slab test and triangle test (dense: under the GPU's
    # mask, else on compacted pairs). Fused arithmetic may round t differently (FMA
    # contraction), so t agrees to 1e-5 and the hit triangles but for near-ties.
    from torchpt.geometry.bvh import TriangleBVH
    v = soup_scene.triangles.vertices
    eager, fused = TriangleBVH(v, probe=probe, dense=dense), TriangleBVH(v, compiled=True, probe=probe, dense=dense)
    lo, hi = scene_bounds(soup_scene)
    o, d = random_rays(lo, hi, 4096, seed=7)
    a, b = eager.query(o, d), fused.query(o, d)
    assert torch.equal(a[1] >= 0, b[1] >= 0) and int((a[1] >= 0).sum()) > 1000
    torch.testing.assert_close(b[0], a[0], rtol=1e-5, atol=0)
    assert float((a[1] != b[1]).float().mean()) < 1e-3
    t_max = a[0].nan_to_num(posinf=1e3) * 0.5
    assert torch.equal(eager.query(o, d, t_max, any_hit=True)[1] >= 0, fused.query(o, d, t_max, any_hit=True)[1] >= 0)
