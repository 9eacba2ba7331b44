"""Embree backend against the torch BVH and embreex's own queries (skipped where Embree
does not run)."""

from pathlib import Path

import pytest
import torch

from torchpt.geometry.accel_testing import camera_rays, compare_hits, load_mesh_scene, mesh_scene, random_rays, scene_bounds
from torchpt.geometry.bvh import BVHIntersector
from torchpt.geometry.transforms import trs
from torchpt.scene_builder import SceneBuilder
from tests.forking import in_forked_child
from tests.no_compiler import run_python

from torchpt.geometry import embree
from torchpt.geometry.embree import MIN_RAYS_PER_THREAD, EmbreeIntersector, EmbreeTriangles

pytestmark = pytest.mark.skipif(not embree.available(), reason="Embree does not run here")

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


def _rays(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    o = torch.rand(n, 3, generator=g) * 1.4 - 0.2
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    return o, d, torch.rand(n, generator=g)


def test_queries_equal_embreex_calls_on_the_same_triangles():
    """The C queries against embreex's own (an independent binding of the same library):
    the same hits, distances and barycentrics bit for bit, and the same occlusion."""
    np = pytest.importorskip("numpy")
    rtcore_scene = pytest.importorskip("embreex.rtcore_scene")
    mesh_construction = pytest.importorskip("embreex.mesh_construction")
    tris = torch.rand(300, 3, 3, generator=torch.Generator().manual_seed(3))
    o, d, t_max = _rays(20000, 4)
    ref_scene = rtcore_scene.EmbreeScene(robust=True)
    mesh_construction.TriangleMesh(ref_scene, tris.numpy())
    o32, d32 = o.numpy(), d.numpy()
    ref = ref_scene.run(o32, d32, output=1)
    t, prim, bary = EmbreeTriangles(tris).closest(o, d)
    hit = ref["primID"] >= 0
    assert 0.2 < hit.mean() < 0.95  # the rays hit something, not everything
    assert (prim.numpy() == ref["primID"]).all()
    assert (t.numpy()[hit] == ref["tfar"][hit]).all() and np.isinf(t.numpy()[~hit]).all()
    assert (bary.numpy()[hit] == np.stack([ref["u"], ref["v"]], 1)[hit]).all() and (bary.numpy()[~hit] == 0).all()
    tm = np.nextafter(t_max.numpy(), np.float32(0)).astype(np.float32)
    ref_occ = ref_scene.run(o32, d32, dists=tm, query="OCCLUDED") != -1
    occ = EmbreeTriangles(tris).occluded(o, d, t_max).numpy()
    assert (occ == ref_occ).all() and 0 < occ.mean() < 1


def test_occlusion_bounds_and_odd_values():
    """A blocker just past t_max does not occlude, one just before it does; an infinite
    or NaN t_max tests the whole ray; a negative one nothing."""
    v = torch.tensor([[[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]]])
    emb = EmbreeTriangles(v)
    o = torch.tensor([[0.0, 0, 2]]).expand(5, 3)
    d = torch.tensor([[0.0, 0, -1]]).expand(5, 3)
    t_max = torch.tensor([1.9999, 2.0001, float("inf"), float("nan"), -1.0])
    assert emb.occluded(o, d, t_max).tolist() == [False, True, True, True, False]
    t, prim, _ = emb.closest(o[:1], d[:1])
    assert t.tolist() == [pytest.approx(2.0, rel=1e-6)] and prim.tolist() == [0]


def test_float64_rays_and_empty_queries():
    b = SceneBuilder()
    m = b.add_material("diffuse", color=0.5)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (1, 1, 1)), m)
    acc = EmbreeIntersector.from_scene(b.build().to("cpu"))
    o = torch.tensor([[0.0, 0, 5]], dtype=torch.float64)
    d = torch.tensor([[0.0, 0, -1]], dtype=torch.float64)
    h = acc.closest_hit(o, d)
    assert h.t.dtype == torch.float64 and h.t.tolist() == [pytest.approx(4.5, rel=1e-6)] and 0 <= h.prim.item() < 12
    e = acc.closest_hit(o[:0], d[:0])
    assert e.t.shape == (0,) and acc.any_hit(o[:0], d[:0], o[:0, 0]).shape == (0,)


@pytest.mark.parametrize("threads", [2, 3])
def test_threaded_queries_equal_one_thread(threads):
    """A query split over threads gives, ray for ray, what one thread gives (hits,
    distances, barycentrics and occlusion), including the range edges."""
    tris = torch.rand(200, 3, 3, generator=torch.Generator().manual_seed(3))
    n = threads * MIN_RAYS_PER_THREAD + 17  # an uneven split into `threads` ranges
    o, d, t_max = _rays(n, 5)
    emb = EmbreeTriangles(tris)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = (*emb.closest(o, d), emb.occluded(o, d, t_max))
        torch.set_num_threads(threads)
        split = (*emb.closest(o, d), emb.occluded(o, d, t_max))
    finally:
        torch.set_num_threads(before)
    for a, b in zip(one, split):
        assert torch.equal(a, b)
    assert (one[1] >= 0).float().mean() > 0.2 and 0 < one[3].float().mean() < 1


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork")
def test_threaded_queries_work_in_a_forked_child():
    """A child forked after the pool started has none of its threads: it must get its own
    pool, not wait for ever on the parent's. The child does no multi-threaded torch work
    (torch's OpenMP can hang in a forked child); the hits come back as bytes."""
    emb = EmbreeTriangles(torch.rand(50, 3, 3, generator=torch.Generator().manual_seed(5)))
    o, d, _ = _rays(2 * MIN_RAYS_PER_THREAD, 6)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        parent = emb.closest(o, d)[1]  # starts the pool in this process

        def child_query():
            torch.set_num_threads(2)  # a forked child may start with one
            return emb.closest(o, d)[1].numpy().tobytes()

        child = in_forked_child(child_query)
    finally:
        torch.set_num_threads(before)
    assert child == parent.numpy().tobytes()


def test_without_a_compiler_auto_takes_the_torch_bvh_and_embree_says_why(tmp_path):
    code = ("from torchpt.geometry import embree\n"
            "from torchpt.geometry.intersect import resolve_accel\n"
            "from torchpt.errors import ConfigError\n"
            "print(embree.available()); print(resolve_accel('auto', 1000, 'cpu'))\n"
            "try:\n    resolve_accel('embree', 1000, 'cpu')\nexcept ConfigError as e:\n    print(e)\n")
    (ok, auto, message), stderr = run_python(code, tmp_path)
    assert ok == "False" and auto == "torch"
    assert "accel 'embree' does not run here" in message and "compiler" in message
    assert stderr.count("Embree (its C queries) is unavailable") == 1, stderr


def test_a_library_that_refuses_a_scene_is_unavailable_and_auto_takes_the_torch_bvh(tmp_path):
    # As a libembree4 built without ray packets does: the queries' library builds, but
    # the probe scene's build fails. Then Embree is unavailable, with the reason, once.
    code = ("from torchpt.geometry import embree\n"
            "from torchpt.geometry.intersect import resolve_accel\n"
            "from torchpt.errors import ConfigError\n"
            "def refuse(self, vertices):\n"
            "    raise RuntimeError('Embree could not build a scene of 1 triangles: this libembree4 was built '\n"
            "                       'without ray packets (EMBREE_RAY_PACKETS)')\n"
            "embree.EmbreeTriangles.__init__ = refuse\n"
            "print(embree.available()); print(resolve_accel('auto', 1000, 'cpu')); print(embree.available())\n"
            "try:\n    resolve_accel('embree', 1000, 'cpu')\nexcept ConfigError as e:\n    print(e)\n")
    (ok, auto, again, message), stderr = run_python(code, tmp_path, compiler=True)
    assert ok == again == "False" and auto == "torch"
    assert "accel 'embree' does not run here" in message and "without ray packets" in message
    assert stderr.count("without ray packets") == 1, stderr
