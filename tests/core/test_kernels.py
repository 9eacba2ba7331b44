"""Intersection kernels against closed forms and a brute-force reference."""

import math

import torch

from torchpt.geometry import kernels
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.transforms import trs
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder


def _tri():
    v0 = torch.tensor([[0.0, 0, 0]])
    v1 = torch.tensor([[1.0, 0, 0]])
    v2 = torch.tensor([[0.0, 1, 0]])
    return v0, v1 - v0, v2 - v0


class TestRayTriangle:
    def test_closed_form_hit(self):
        v0, e1, e2 = _tri()
        o = torch.tensor([[0.25, 0.5, 2.0]])
        d = torch.tensor([[0.0, 0, -1]])
        t, b1, b2 = kernels.ray_triangle(o, d, v0, e1, e2)
        assert torch.allclose(t, torch.tensor([2.0]))
        assert torch.allclose(b1, torch.tensor([0.25])) and torch.allclose(b2, torch.tensor([0.5]))

    def test_two_sided_and_behind(self):
        v0, e1, e2 = _tri()
        o = torch.tensor([[0.2, 0.2, -3.0], [0.2, 0.2, 3.0]])
        d = torch.tensor([[0.0, 0, 1], [0.0, 0, 1]])  # second ray points away
        t, _, _ = kernels.ray_triangle(o, d, v0, e1, e2)
        assert t[0] == 3.0 and math.isinf(t[1])

    def test_parallel_and_in_plane_rays_miss_without_nan(self):
        v0, e1, e2 = _tri()
        o = torch.tensor([[0.2, 0.2, 1.0], [-1.0, 0.2, 0.0], [0.2, 0.2, 0.0]])
        d = torch.tensor([[1.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
        t, b1, b2 = kernels.ray_triangle(o, d, v0, e1, e2)
        assert torch.isinf(t).all() and torch.isfinite(b1).all() and torch.isfinite(b2).all()

    def test_outside_barycentric_range(self):
        v0, e1, e2 = _tri()
        o = torch.tensor([[0.6, 0.6, 1.0], [-0.01, 0.5, 1.0]])
        d = torch.tensor([[0.0, 0, -1], [0.0, 0, -1]])
        t, _, _ = kernels.ray_triangle(o, d, v0, e1, e2)
        assert torch.isinf(t).all()


class TestRaySphere:
    def test_closed_form_outside_and_inside(self):
        o = torch.tensor([[0.0, 0, 3.0], [0.0, 0, 0.0], [0.1, 0.2, -0.1]])
        d = torch.nn.functional.normalize(torch.tensor([[0.0, 0, -1], [1.0, 0, 0], [0.3, -0.5, 0.8]]), dim=-1)
        t = kernels.ray_unit_sphere(o, d)
        assert torch.allclose(t[0], torch.tensor(2.5))
        assert torch.allclose(t[1], torch.tensor(0.5))
        p = o[2] + t[2] * d[2]
        assert torch.allclose(p.norm(), torch.tensor(0.5), atol=1e-6)

    def test_grazing_and_miss(self):
        o = torch.tensor([[0.5, 0.0, 5.0], [0.5001, 0.0, 5.0], [0.0, 0.0, 5.0]])
        d = torch.tensor([[0.0, 0, -1], [0.0, 0, -1], [0.0, 0, 1]])
        t = kernels.ray_unit_sphere(o, d)
        assert torch.allclose(t[0], torch.tensor(5.0), atol=1e-3)
        assert torch.isinf(t[1]) and torch.isinf(t[2])

    def test_far_away_is_stable(self):
        # Cancellation in the naive quadratic loses the hit at large distances.
        o = torch.tensor([[0.0, 0.0, 1e4]])
        d = torch.tensor([[0.0, 0.0, -1.0]])
        t = kernels.ray_unit_sphere(o, d)
        assert abs(float(t[0]) - (1e4 - 0.5)) < 2e-3


class TestRayAABB:
    def test_axis_aligned_rays_divide_by_zero(self):
        bmin, bmax = torch.tensor([-1.0, -1, -1]), torch.tensor([1.0, 1, 1])
        o = torch.tensor([[0.0, 0, 5], [2.0, 0, 5], [1.0, 0, 5], [0.0, 0, 0]])
        d = torch.tensor([[0.0, 0, -1], [0.0, 0, -1], [0.0, 0, -1], [1.0, 0, 0]])
        with torch.no_grad():
            tn, tf, hit = kernels.ray_aabb(o, 1.0 / d, bmin, bmax)
        assert hit.tolist() == [True, False, True, True]  # third ray: origin on the slab plane
        assert torch.isfinite(tn).all()
        assert float(tn[0]) == 4.0 and float(tn[3]) == 0.0

    def test_matches_brute_force_sampling(self):
        g = torch.Generator().manual_seed(0)
        o = torch.randn(2000, 3, generator=g) * 3
        d = torch.nn.functional.normalize(torch.randn(2000, 3, generator=g), dim=-1)
        bmin, bmax = torch.tensor([-1.0, -0.5, -2]), torch.tensor([1.0, 0.5, 0.3])
        _, _, hit = kernels.ray_aabb(o, 1.0 / d, bmin, bmax)
        ts = torch.linspace(0, 20, 4001)
        p = o[:, None] + ts[None, :, None] * d[:, None]
        inside = ((p >= bmin) & (p <= bmax)).all(-1).any(-1)
        assert (hit | ~inside).all()  # never culls a true hit
        assert (hit != inside).float().mean() < 0.01  # misses agree except within a sampling step


def _random_scene(seed=0):
    g = torch.Generator().manual_seed(seed)
    b = SceneBuilder("soup")
    m = b.add_material("diffuse", color=0.5)
    for _ in range(3):
        v = torch.rand(30, 3, generator=g) * 4 - 2
        f = torch.randint(0, 30, (40, 3), generator=g)
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        b.add_mesh(v, f, None, m)
    b.add_cube(trs((0, 0, 3), (10, 20, 30), (1, 2, 0.5)), m)
    b.add_sphere(trs((1, 1, -1), (0, 30, 0), (1, 2, 1)), m)
    b.add_sphere(trs((-1, 0, 0), (0, 0, 0), (0.5, 0.5, 0.5)), m)
    b.camera = Camera()
    return b.build()


class TestBruteForce:
    def test_closest_hit_equals_dense_reference(self):
        scene = _random_scene()
        g = torch.Generator().manual_seed(1)
        o = torch.randn(3000, 3, generator=g) * 3
        d = torch.nn.functional.normalize(torch.randn(3000, 3, generator=g), dim=-1)
        hit = BruteForce.from_scene(scene, pair_budget=5000).closest_hit(o, d)
        # Dense reference: every ray against every triangle and sphere.
        v = scene.triangles.vertices
        t_tri, _, _ = kernels.ray_triangle(o[:, None], d[:, None], v[None, :, 0], v[None, :, 1] - v[None, :, 0],
                                           v[None, :, 2] - v[None, :, 0])
        sp = scene.spheres
        o_obj = torch.einsum("sij,nj->nsi", sp.to_object[:, :, :3], o) + sp.to_object[:, :, 3]
        d_obj = torch.einsum("sij,nj->nsi", sp.to_object[:, :, :3], d)
        t_sph = kernels.ray_unit_sphere(o_obj, d_obj)
        t_all = torch.cat([t_tri, t_sph], dim=1)
        t_ref, prim_ref = t_all.min(dim=1)
        prim_ref = torch.where(torch.isfinite(t_ref), prim_ref, -1)
        assert torch.equal(hit.prim >= 0, prim_ref >= 0)
        assert torch.allclose(hit.t[prim_ref >= 0], t_ref[prim_ref >= 0], rtol=1e-6)
        agree = (hit.prim == prim_ref) | (t_all.gather(1, hit.prim.clamp_min(0)[:, None])[:, 0] == t_ref)
        assert agree.all()

    def test_sphere_hit_in_world_units(self):
        b = SceneBuilder()
        m = b.add_material("diffuse")
        b.add_sphere(trs((0, 0, 0), (0, 0, 0), (2, 4, 2)), m)  # ellipsoid, semi-axes 1, 2, 1
        s = b.build()
        o = torch.tensor([[0.0, 10.0, 0.0], [5.0, 0.0, 0.0]])
        d = torch.tensor([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])
        hit = BruteForce.from_scene(s).closest_hit(o, d)
        assert torch.allclose(hit.t, torch.tensor([8.0, 4.0]), atol=1e-5)
