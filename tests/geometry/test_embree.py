"""Embree backend against the torch BVH (skipped without embreex)."""

from pathlib import Path

import pytest
import torch

from torchpt.geometry.accel_testing import camera_rays, compare_hits, load_mesh_scene, mesh_scene, random_rays, scene_bounds
from torchpt.geometry.bvh import BVHIntersector
from torchpt.geometry.transforms import trs
from torchpt.scene_builder import SceneBuilder
from tests.forking import in_forked_child

pytest.importorskip("embreex")
from torchpt.geometry.embree import EmbreeIntersector  # noqa: E402

BUNNY = Path(__file__).resolve().parents[2].parent / "shared" / "assets" / "bunny.obj"


def test_barycentric_convention():
    """Embree's (u, v) are the weights of corners 1 and 2, like ours."""
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    sc = mesh_scene(v, torch.tensor([[0, 1, 2]]))
    o = torch.tensor([[0.2, 0.3, 1.0], [0.2, 0.3, -1.0], [0.7, 0.7, 1.0]])
    d = torch.tensor([[0.0, 0, -1], [0, 0, 1], [0, 0, -1]])
    h = EmbreeIntersector.from_scene(sc).closest_hit(o, d)
    assert h.prim.tolist() == [0, 0, -1]  # two-sided, and a miss
    assert torch.allclose(h.bary[:2], torch.tensor([[0.2, 0.3], [0.2, 0.3]]))
    assert torch.allclose(h.t[:2], torch.ones(2)) and torch.isinf(h.t[2])


@pytest.mark.skipif(not BUNNY.is_file(), reason="bunny.obj is not present")
@pytest.mark.parametrize("kind", ["random", "camera"])
def test_bunny_matches_torch_bvh(kind):
    sc = load_mesh_scene(BUNNY)
    lo, hi = scene_bounds(sc)
    o, d = random_rays(lo, hi, 20000, seed=11) if kind == "random" else camera_rays(lo, hi, 96)
    ref = BVHIntersector.from_scene(sc).closest_hit(o, d)
    got = EmbreeIntersector.from_scene(sc).closest_hit(o, d)
    # Embree has its own float32 triangle test: a few grazing rays may differ, t to ~1e-4.
    r = compare_hits(ref, got, rtol=2e-4)
    assert r["mask_diff"] <= 1e-4 * r["n"] and r["t_rel"] <= 2e-4 and r["id_diff_not_tie"] <= 1e-4 * r["n"], r
    same = ref.prim == got.prim
    assert torch.allclose(ref.bary[same], got.bary[same], atol=2e-4)
    tm = torch.rand(o.shape[0], generator=torch.Generator().manual_seed(12)) * float((hi - lo).norm())
    a, b = BVHIntersector.from_scene(sc).any_hit(o, d, tm), EmbreeIntersector.from_scene(sc).any_hit(o, d, tm)
    assert int((a != b).sum()) <= 1e-3 * o.shape[0]


def test_spheres_merged():
    b = SceneBuilder()
    m = b.add_material("diffuse", color=0.5)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (1, 1, 1)), m)
    b.add_sphere(trs((0, 0, 2), (0, 0, 0), (1, 1, 1)), m)
    sc = b.build().to("cpu")
    o = torch.tensor([[0.0, 0, 5], [0.1, 0.1, 1.0], [3, 3, 3]])
    d = torch.tensor([[0.0, 0, -1], [0, 0, -1], [1, 0, 0]])
    h = EmbreeIntersector.from_scene(sc).closest_hit(o, d)
    assert h.prim.tolist()[0] == 12 and 0 <= h.prim.tolist()[1] < 12 and h.prim.tolist()[2] == -1
    assert torch.allclose(h.t[:2], torch.tensor([2.5, 0.5]))
    hit = EmbreeIntersector.from_scene(sc).any_hit(o, d, torch.tensor([2.4, 0.6, 10.0]))
    assert hit.tolist() == [False, True, False]


@pytest.mark.parametrize("threads", [2, 3])
def test_threaded_queries_equal_one_call(threads):
    """A query split over threads gives, ray for ray, what one embreex call over all the
    rays gives (hits, distances, barycentrics and occlusion), including the chunk edges."""
    from torchpt.geometry.embree import MIN_RAYS_PER_THREAD, EmbreeTriangles

    g = torch.Generator().manual_seed(3)
    tris = torch.rand(200, 3, 3, generator=g)
    n = threads * MIN_RAYS_PER_THREAD + 17  # an uneven split
    o = torch.rand(n, 3, generator=g) * 1.4 - 0.2
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    t_max = torch.rand(n, generator=g)
    emb = EmbreeTriangles(tris)
    o32, d32, t32 = (x.numpy().astype("float32") for x in (o, d, t_max))
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        assert emb.chunks(n) is not None and len(emb.chunks(n)) == threads + 1  # it does split
        got, occ = emb.closest(o32, d32), emb.occluded(o32, d32, t32)
    finally:
        torch.set_num_threads(before)
    ref = emb.scene.run(o32, d32, output=1)
    for key in ("tfar", "primID", "u", "v"):
        assert (got[key] == ref[key]).all(), key
    assert (ref["primID"] >= 0).mean() > 0.2  # the rays do hit something
    ref_occ = emb.scene.run(o32, d32, dists=t32, query="OCCLUDED") != -1
    assert (occ == ref_occ).all() and 0 < occ.mean() < 1


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork")
def test_threaded_queries_work_in_a_forked_child():
    """A child forked after the pool started has none of its threads: it must get its own
    pool, not wait for ever on the parent's."""
    from torchpt.geometry.embree import MIN_RAYS_PER_THREAD, EmbreeTriangles

    emb = EmbreeTriangles(torch.rand(50, 3, 3, generator=torch.Generator().manual_seed(5)))
    n = 2 * MIN_RAYS_PER_THREAD
    o = (torch.rand(n, 3) * 1.4 - 0.2).numpy()
    d = torch.nn.functional.normalize(torch.randn(n, 3), dim=1).numpy()
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        parent = emb.closest(o, d)["primID"]  # starts the pool in this process

        def child_query():
            torch.set_num_threads(2)  # a forked child may start with one
            assert emb.chunks(n) is not None
            return emb.closest(o, d)["primID"].tolist()

        child = in_forked_child(child_query)
    finally:
        torch.set_num_threads(before)
    assert child == parent.tolist()
