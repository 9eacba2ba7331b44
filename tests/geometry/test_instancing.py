"""Two-level instancing: an instanced scene answers and renders as the same scene flattened."""

from __future__ import annotations

import math

import pytest
import torch

from torchpt.api import render
from torchpt.bench.stress import transform_scene
from torchpt.config import RenderSettings
from torchpt.geometry import embree
from torchpt.geometry.accel_testing import camera_rays, compare_hits, random_rays
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.intersect import make_intersector
from torchpt.geometry.surface import SurfaceEvaluator
from torchpt.geometry.transforms import scaling, trs
from torchpt.rays import HitBatch
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder

ACCELS = ["brute", "torch"] + (["embree"] if embree.available() else [])
# Non-uniform scale, rotation, a mirror (negative determinant) and a material override.
USES = [(trs((-1.6, 1.0, 0.0), (0, 30, 0), (1.0, 1.5, 0.7)), None),
        (trs((0.0, 0.8, 0.5), (20, 0, 45), (0.8, 0.8, 0.8)), None),
        (trs((1.6, 1.0, 0.0), (0, -40, 10), (0.9, 1.2, 1.0)) @ scaling((-1, 1, 1)), "override")]


def uv_sphere(rings: int = 8, segments: int = 12):
    """A lat-long sphere of radius 0.5: vertices, faces, normals, uvs; per-face materials 0/1."""
    th = torch.linspace(0, math.pi, rings + 1, dtype=torch.float64)
    ph = torch.linspace(0, 2 * math.pi, segments + 1, dtype=torch.float64)
    T, P = torch.meshgrid(th, ph, indexing="ij")
    n = torch.stack([T.sin() * P.cos(), T.cos(), T.sin() * P.sin()], -1).reshape(-1, 3)
    uv = torch.stack([P / (2 * math.pi), 1 - T / math.pi], -1).reshape(-1, 2)
    idx = torch.arange((rings + 1) * (segments + 1)).reshape(rings + 1, segments + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = torch.cat([torch.stack([a, c, b], -1)[:-1], torch.stack([a, d, c], -1)[1:]]).reshape(-1, 3)
    return 0.5 * n, faces, n, uv


def build(instancing: bool = True, emissive_mesh: bool = False):
    """A floor, a light, a sphere and one mesh used three times (one with another material)."""
    b = SceneBuilder("inst", instancing=instancing)
    b.camera = Camera(eye=(0, 2, 6), lookat=(0, 1, 0), fov_y=45, width=24, height=18)
    white = b.add_material("diffuse", color=0.7)
    red = b.add_material("diffuse", color=(0.8, 0.2, 0.1))
    glossy = b.add_material("pbr", color=(0.2, 0.5, 0.8), roughness=0.3)
    light = b.add_material("emitter", emission=15.0)
    b.add_cube(trs((0, -0.05, 0), scale=(8, 0.1, 8)), white, name="floor")
    v, f, n, uv = uv_sphere()
    per_face = (torch.arange(len(f)) % 2) * (red - white) + white
    for i, (m, mat) in enumerate(USES):
        material = (light if emissive_mesh else glossy) if mat == "override" else per_face
        b.add_mesh(v, f, m, material, normals=n, uvs=uv, name=f"ball{i}", instance_key="ball")
    b.add_cube(trs((0, 4, 0), scale=(1.5, 0.05, 1.5)), light, name="lamp")
    b.add_sphere(trs((0, 0.4, 1.6), scale=(0.8, 0.8, 0.8)), glossy)
    return b.build()


def test_two_meshes_in_ray_chunks():
    """Two bottom-level meshes with their instances interleaved, and (ray, instance) tests in chunks."""
    scenes = []
    for instancing in (True, False):
        b = SceneBuilder("two", instancing=instancing)
        m = b.add_material("diffuse")
        for i in range(6):
            v, f, n, uv = uv_sphere(*((8, 12) if i % 2 else (4, 7)))
            b.add_mesh(v, f, trs((i - 2.5, 0.3 * i, 0), (10 * i, 0, 0), (1, 1 + 0.1 * i, 1)), m, normals=n,
                       name=f"m{i}", instance_key=i % 2)
        scenes.append(b.build())
    inst, flat = scenes
    assert inst.instances.num_meshes == 2 and inst.instances.mesh.tolist() == [0, 1, 0, 1, 0, 1]
    o, d = rays(flat, 3000)
    ref = BruteForce.from_scene(flat).closest_hit(o, d)
    for accel in ("brute", "torch"):
        ix = make_intersector(inst, accel)
        ix.pair_budget = 1000  # many ray chunks
        got = ix.closest_hit(o, d)
        # Some random origins lie a few thousandths from a surface: there float32 rounding of
        # the world positions (~4e-7 absolute) is 1e-4 of t.
        r = compare_hits(ref, HitBatch(t=got.t, prim=flat_ids(inst, flat, got.prim), bary=got.bary), rtol=1e-4)
        assert r["ok"] and r["hits"] > 500, (accel, str(r))
        t_max = torch.where(ref.hit, ref.t * 0.5, 3.0)
        assert torch.equal(ix.any_hit(o, d, t_max), BruteForce.from_scene(flat).any_hit(o, d, t_max))
        assert torch.equal(ix.any_hit(o, d, torch.where(ref.hit, ref.t * 1.01, 3.0)), ref.hit)


@pytest.fixture(scope="module")
def scenes():
    return build(True), build(False)


def flat_ids(inst, flat, prim: torch.Tensor) -> torch.Tensor:
    """Ids of the instanced scene's hits in the flattened scene's numbering (by object name)."""
    start = dict(zip(flat.objects.names, flat.objects.start.tolist()))
    out = torch.full_like(prim, -1)
    T = 0 if inst.triangles is None else len(inst.triangles)
    for k, name in enumerate([] if inst.objects is None else inst.objects.names):
        s, c = int(inst.objects.start[k]), int(inst.objects.count[k])
        sel = (prim >= s) & (prim < s + c)
        out = torch.where(sel, prim - s + start[name], out)
    sph = (prim >= T) & (prim < inst.num_flat_prims)
    out = torch.where(sph, prim - T + len(flat.triangles), out) if inst.spheres is not None else out
    I = inst.instances
    for k, name in enumerate(I.names):
        s = inst.num_flat_prims + int(I.offset[k])
        sel = (prim >= s) & (prim < s + int(I.count[I.mesh[k]]))
        out = torch.where(sel, prim - s + start[name], out)
    return out


def rays(scene, n=4000):
    lo, hi = scene.bounds()
    o1, d1 = random_rays(lo.float(), hi.float(), n, seed=3)
    o2, d2 = camera_rays(lo.float(), hi.float(), 48)
    return torch.cat([o1, o2]), torch.cat([d1, d2])


class TestInstances:
    def test_mesh_stored_once(self, scenes):
        inst, flat = scenes
        n_ball = len(uv_sphere()[1])
        assert len(inst.instances) == 3 and inst.instances.num_meshes == 1
        assert inst.instances.vertices.shape == (n_ball, 3, 3)
        assert inst.instances.normals.shape == (n_ball, 3, 3) and inst.instances.uvs.shape == (n_ball, 3, 2)
        assert len(inst.triangles) == 24 and len(flat.triangles) == 24 + 3 * n_ball and flat.instances is None
        assert inst.info["instances"] == {"meshes": 1, "instances": 3, "triangles_stored": n_ball,
                                          "triangles_placed": 3 * n_ball, "names": ["ball0", "ball1", "ball2"]}
        assert inst.instances.material.tolist() == [-1, -1, 2]
        assert torch.allclose(torch.stack(inst.bounds()), torch.stack(flat.bounds()), atol=1e-6)
        assert inst.features()["instances"] and inst.features()["vertex_normals"]

    def test_emissive_and_single_uses_flattened(self):
        s = build(True, emissive_mesh=True)  # the emissive use is flattened; two remain instanced
        assert len(s.instances) == 2 and s.instances.names == ["ball0", "ball1"]
        assert "ball2" in s.objects.names
        b = SceneBuilder()
        m = b.add_material("diffuse")
        v, f, _, _ = uv_sphere()
        b.add_mesh(v, f, None, m, instance_key="once")
        assert b.build().instances is None

    @pytest.mark.parametrize("accel", ACCELS)
    def test_closest_and_any_hit_match_flattened(self, scenes, accel):
        inst, flat = scenes
        o, d = rays(flat)
        ref = BruteForce.from_scene(flat).closest_hit(o, d)
        got = make_intersector(inst, accel).closest_hit(o, d)
        mapped = HitBatch(t=got.t, prim=flat_ids(inst, flat, got.prim), bary=got.bary)
        r = compare_hits(ref, mapped)
        assert r["ok"], r
        assert r["hits"] > 1000
        t_max = torch.where(torch.isfinite(ref.t), ref.t * torch.rand(len(ref.t), generator=torch.Generator().manual_seed(1)) * 2,
                            torch.full_like(ref.t, 5.0))
        near = ((t_max - ref.t).abs() <= 1e-4 * ref.t.abs())
        any_ref = BruteForce.from_scene(flat).any_hit(o, d, t_max)
        any_got = make_intersector(inst, accel).any_hit(o, d, t_max)
        assert bool((any_ref == any_got)[~near].all())
        assert bool(any_got[~near].any()) and not bool(any_got[~near].all())

    def test_surfaces_match_flattened(self, scenes):
        inst, flat = scenes
        o, d = rays(flat)
        hi = make_intersector(inst, "brute").closest_hit(o, d)
        hf = BruteForce.from_scene(flat).closest_hit(o, d)
        same = (flat_ids(inst, flat, hi.prim) == hf.prim) & (hf.prim >= 0)
        assert int(same.sum()) > 1000 and bool((hi.prim[same] >= inst.num_flat_prims).any())
        si = SurfaceEvaluator(inst, tangents=True)(o, d, hi).select(same)
        sf = SurfaceEvaluator(flat, tangents=True)(o, d, hf).select(same)
        # Flattened corners were mapped in float64 and rounded once; an instance's are rounded in
        # object space and mapped in float32 at the hit: a few ulps of the world position apart.
        assert torch.allclose(si.position, sf.position, atol=3e-5)
        assert torch.allclose(si.geo_normal, sf.geo_normal, atol=1e-5)
        assert torch.allclose(si.shading_normal, sf.shading_normal, atol=1e-5)
        assert torch.allclose(si.uv, sf.uv, atol=1e-5)  # barycentrics of the mapped ray: rounding
        assert torch.equal(si.material, sf.material) and torch.equal(si.front_face, sf.front_face)
        assert torch.equal(si.tangent[:, 3], sf.tangent[:, 3])  # handedness, mirrored instance included
        # Tangent directions: tangents are computed from world geometry for flattened meshes,
        # so under non-uniform scale only the direction within the surface roughly agrees.
        cos = torch.nn.functional.cosine_similarity(si.tangent[:, :3], sf.tangent[:, :3], dim=-1)
        assert float(cos.min()) > 0.9

    @pytest.mark.parametrize("accel", ACCELS)
    def test_render_matches_flattened(self, scenes, accel):
        inst, flat = scenes
        s = RenderSettings(accel=accel)
        a = render(inst, spp=4, seed=5, settings=s).color
        b = render(flat, spp=4, seed=5, settings=s).color
        assert float(b.mean()) > 0.05
        # The same paths up to rounding: a ray grazing an edge may take another bounce.
        close = ((a - b).abs() <= 1e-4 + 1e-4 * b.abs()).all(-1)
        assert float(close.float().mean()) > 0.97, float(close.float().mean())
        assert float((a - b).abs().mean()) < 2e-3

    def test_float64_and_recentred(self, scenes):
        inst, flat = scenes
        o, d = rays(flat, 1000)
        i64, f64 = inst.to("cpu", torch.float64), flat.to("cpu", torch.float64)
        r = compare_hits(BruteForce.from_scene(f64).closest_hit(o.double(), d.double()),
                         _mapped(inst, flat, make_intersector(i64, "torch").closest_hit(o.double(), d.double())),
                         rtol=1e-5)  # both were rounded to float32 at build, in different spaces
        assert r["ok"], r
        far_i, far_f = (transform_scene(build(inst_), 1.0, (3e4, 0, 0)) for inst_ in (True, False))
        (ci, shift), (cf, shift_f) = far_i.recentered(), far_f.recentered()
        assert torch.equal(shift, shift_f) and float(shift[0]) != 0
        assert torch.allclose(torch.stack(ci.bounds()), torch.stack(cf.bounds()), atol=1e-3)
        # Recentred, the instances sit where they were, moved by (offset - shift) (to float32
        # rounding at 3e4), and each to_object is the inverse of its to_world.
        move = (torch.tensor([3e4, 0, 0], dtype=torch.float64) - shift).float()
        assert torch.equal(ci.instances.to_world[:, :, :3], inst.instances.to_world[:, :, :3])
        assert torch.allclose(ci.instances.to_world[:, :, 3], inst.instances.to_world[:, :, 3] + move, atol=4e-3)
        full = lambda m: torch.cat([m.double(), torch.tensor([[[0, 0, 0, 1.0]]], dtype=torch.float64)  # noqa: E731
                                    .expand(len(m), 1, 4)], 1)
        eye = full(ci.instances.to_object) @ full(ci.instances.to_world)
        assert torch.allclose(eye, torch.eye(4, dtype=torch.float64).expand_as(eye), atol=1e-6)
        r = compare_hits(make_intersector(inst, "brute").closest_hit(o, d),
                         make_intersector(ci, "brute").closest_hit(o + move, d), rtol=1e-2)
        assert r["mask_diff"] <= 0.01 * r["n"], r


def _mapped(inst, flat, h: HitBatch) -> HitBatch:
    return HitBatch(t=h.t, prim=flat_ids(inst, flat, h.prim), bary=h.bary)


def test_gradients_match_flattened():
    """Material gradients flow through instance hits (emission too: every row then asks the
    light sampler for the pdf of what it hit, instance triangles included)."""
    grads = []
    for instancing in (True, False):
        s = build(instancing)
        s.camera.width, s.camera.height = 12, 9
        for key in ("materials.base_color", "materials.emission"):
            s.parameters()[key].requires_grad_(True)
        out = render(s, spp=2, seed=1, settings=RenderSettings(accel="brute", max_depth=3)).color
        out.sum().backward()
        grads.append([s.parameters()[k].grad for k in ("materials.base_color", "materials.emission")])
    (bi, ei), (bf, ef) = grads
    assert float(bi[2].abs().sum()) > 0 and float(bi[1].abs().sum()) > 0  # override and face materials
    assert torch.allclose(bi, bf, rtol=0.05, atol=1e-3) and torch.allclose(ei, ef, rtol=0.05, atol=1e-3)


def test_flattened_renders_as_built_flat(scenes):
    """``Scene.flattened()`` expands the instances into world triangles: the same hits and image
    as the scene built flat (tools that read ``triangles`` only use it)."""
    inst, flat = scenes
    ex = inst.flattened()
    assert ex.instances is None and len(ex.triangles) == len(flat.triangles)
    assert sorted(ex.objects.names) == sorted(flat.objects.names)
    o, d = rays(flat, 2000)
    a, b = BruteForce.from_scene(ex).closest_hit(o, d), make_intersector(inst, "brute").closest_hit(o, d)
    assert torch.equal(a.hit, b.hit) and torch.allclose(a.t, b.t, rtol=1e-5, atol=1e-6)
    sa, sb = (SurfaceEvaluator(s, tangents=True)(o, d, h).select(a.hit) for s, h in ((ex, a), (inst, b)))
    assert torch.allclose(sa.shading_normal, sb.shading_normal, atol=1e-4)
    assert torch.equal(sa.material, sb.material) and torch.allclose(sa.uv, sb.uv, atol=1e-4)
    assert torch.allclose(sa.tangent, sb.tangent, atol=1e-4)
    s = RenderSettings(accel="brute")
    ia, fa = render(ex, spp=2, seed=2, settings=s).color, render(flat, spp=2, seed=2, settings=s).color
    assert float((ia - fa).abs().mean()) < 2e-3
