"""Light sampling: solid-angle pdfs, closed-form irradiance, NEE vs naive agreement."""

import math
import warnings

import pytest
import torch

import torchpt
from torchpt.config import RenderSettings
from torchpt.geometry.brute import BruteForce
from torchpt.geometry.surface import SurfaceEvaluator
from torchpt.geometry.transforms import trs
from torchpt.lights import LightSampler
from torchpt.sampling import uniform_sphere
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder
from scenes_for_tests import cornell


def _light_scene(kind, scale=(2, 2, 2), at=(0, 0, 5), radiance=3.0):
    b = SceneBuilder()
    em = b.add_material("emitter", emission=[radiance] * 3)
    if kind == "sphere":
        b.add_sphere(trs(at, (10, 20, 30), scale), em)
    elif kind == "quad":
        v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) * torch.tensor(scale[:2] + (1,))
        b.add_mesh(v, torch.tensor([[0, 1, 2], [0, 2, 3]]), trs(at, (10, 20, 30), (1, 1, 1)), em)
    else:
        b.add_cube(trs(at, (10, 20, 30), scale), em)
    b.camera = Camera()
    return b.build()


@pytest.mark.parametrize("kind,scale", [("sphere", (2, 2, 2)), ("quad", (2, 1, 1))])
def test_pdf_integrates_to_one_over_directions(kind, scale):
    """For lights whose every sampled point is visible (a cap; a quad) the pdf integrates to 1."""
    scene = _light_scene(kind, scale)
    lights, acc, surf = LightSampler(scene), BruteForce.from_scene(scene), SurfaceEvaluator(scene)
    g = torch.Generator().manual_seed(0)
    n = 400_000
    d = uniform_sphere(torch.rand(n, 2, generator=g))
    o = torch.zeros(n, 3)
    hit = acc.closest_hit(o, d)
    ok = hit.prim >= 0
    s = surf(o[ok], d[ok], hit.select(ok))
    pdf = lights.pdf(o[ok], d[ok], hit.t[ok], hit.prim[ok], s.position, s.geo_normal)
    # Uniform directions: E[pdf * 4 pi] over the sphere of directions = integral of pdf = 1.
    estimate = float(pdf.sum()) * 4 * math.pi / n
    assert abs(estimate - 1.0) < 0.02


@pytest.mark.parametrize("kind,scale", [("sphere", (2, 2, 2)), ("sphere", (1, 3, 2)), ("cube", (2, 1, 3))])
def test_sample_pdf_matches_evaluated_pdf(kind, scale):
    scene = _light_scene(kind, scale)
    lights, acc, surf = LightSampler(scene), BruteForce.from_scene(scene), SurfaceEvaluator(scene)
    g = torch.Generator().manual_seed(1)
    n = 2000
    o = torch.randn(n, 3, generator=g) * 0.3
    ls = lights.sample(o, torch.rand(n, 3, generator=g))
    hit = acc.closest_hit(o, ls.direction)
    assert (hit.prim >= 0).all()
    s = surf(o, ls.direction, hit)
    # Sampled points are on the near surface (cap) or anywhere (area): compare where unoccluded.
    front = (hit.t - ls.distance).abs() < 1e-3 * ls.distance
    pdf = lights.pdf(o, ls.direction, hit.t, hit.prim, s.position, s.geo_normal)
    assert front.float().mean() > 0.3
    rel = ((pdf[front] - ls.pdf[front]).abs() / ls.pdf[front])
    # pdf ~ 1/cos at the light: grazing samples amplify float error, so bound the bulk tightly.
    assert float(rel.quantile(0.95)) < 1e-3 and float(rel.median()) < 1e-5


@pytest.mark.parametrize("kind,scale", [("sphere", (1, 3, 2)), ("cube", (2, 1, 3)), ("sphere", (2, 2, 2))])
def test_light_sampling_irradiance_matches_bsdf_sampling(kind, scale):
    """Area-sampled lights also put samples on their hidden side; shadow rays must remove
    exactly those. Irradiance by light sampling equals irradiance by cosine sampling."""
    from torchpt.sampling import cosine_hemisphere

    scene = _light_scene(kind, scale, at=(0.3, -0.2, 4))
    lights, acc = LightSampler(scene), BruteForce.from_scene(scene)
    g = torch.Generator().manual_seed(5)
    n = 400_000
    o = torch.zeros(n, 3)
    ls = lights.sample(o, torch.rand(n, 3, generator=g))
    blocked = acc.any_hit(o, ls.direction, ls.distance * (1 - 1e-4))
    f = ls.radiance[:, 0] * ls.direction[:, 2].clamp_min(0) / ls.pdf.clamp_min(1e-30) * (~blocked)
    # Reference: cosine-weighted directions about +z; E = pi * mean(L(hit)).
    d = cosine_hemisphere(torch.rand(n, 2, generator=g))
    hit = acc.closest_hit(o, d)
    ref = math.pi * 3.0 * (hit.prim >= 0).float()
    se = math.sqrt(float(f.var() + ref.var()) / n)
    assert abs(float(f.mean() - ref.mean())) < 4 * se


def test_sphere_light_irradiance_closed_form():
    # A point at distance D facing a sphere of radius R and radiance L: E = pi L (R / D)^2.
    R, D, L = 1.0, 4.0, 3.0
    scene = _light_scene("sphere", (2 * R,) * 3, at=(0, 0, D), radiance=L)
    lights = LightSampler(scene)
    g = torch.Generator().manual_seed(2)
    n = 100_000
    ls = lights.sample(torch.zeros(n, 3), torch.rand(n, 3, generator=g))
    E = (ls.radiance[:, 0] * ls.direction[:, 2].clamp_min(0) / ls.pdf).mean()
    assert abs(float(E) - math.pi * L * (R / D) ** 2) < 2e-3 * math.pi * L * (R / D) ** 2


def test_zero_area_lights_are_dropped_and_reported():
    b = SceneBuilder("flat")
    em = b.add_material("emitter", emission=[0, 0, 0])  # emits nothing: never sampled
    em2 = b.add_material("emitter", emission=[1, 1, 1])
    b.add_cube(trs((0, 0, 5), (0, 0, 0), (1, 1, 1)), em)
    b.add_sphere(trs((0, 3, 5), (0, 0, 0), (1, 1, 1)), em2)
    b.camera = Camera()
    scene = b.build()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        lights = LightSampler(scene)
    assert lights.num_lights == 1 and lights.dropped == 12 and any("dropped" in str(x.message) for x in w)


def _block_z(a, b, block=16):
    h, w = a.color.shape[:2]
    mean_a = a.color.reshape(h // block, block, w // block, block, 3).mean((1, 3))
    mean_b = b.color.reshape(h // block, block, w // block, block, 3).mean((1, 3))
    var = (a.variance + b.variance).reshape(h // block, block, w // block, block, 3).sum((1, 3)) / block**4
    return (mean_a - mean_b).abs() / var.sqrt().clamp_min(1e-12)


@pytest.mark.parametrize("glass", [False, True])
def test_nee_and_naive_agree_within_noise(glass):
    scene = cornell(32, 32, depth=4, glass=glass)
    naive = torchpt.render(scene, spp=64, seed=11, settings=RenderSettings(integrator="naive"))
    nee = torchpt.render(scene, spp=16, seed=12, settings=RenderSettings(integrator="nee"))
    z = _block_z(naive, nee)
    assert float(z.max()) < 3.0, z
    # And NEE is far less noisy per sample on this small-light scene.
    assert float(nee.variance.mean()) * 16 < 0.5 * float(naive.variance.mean()) * 64


@pytest.mark.parametrize("masked_shadows", [False, True])
def test_no_nan_at_grazing_angles_and_on_the_light(masked_shadows):
    # Both shadow-ray schemes (GPUs trace every row under a mask, CPUs compact).
    from torchpt.config import RenderSettings
    from torchpt.options import TracerOptions
    # A light lying on the floor plane (shading points on and next to it), grazing camera rays.
    b = SceneBuilder("grazing")
    em = b.add_material("emitter", emission=[4, 4, 4])
    white = b.add_material("diffuse", color=0.8)
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (20, 0.01, 20)), white)
    b.add_cube(trs((0, 0.005, 0), (0, 0, 0), (1, 1e-6, 1)), em)  # a very thin light on the floor
    b.add_sphere(trs((0, 1e-3, 3), (0, 0, 0), (1, 1, 1)), em)
    b.camera = Camera(eye=(0, 0.02, 8), lookat=(0, 0.02, 0), fov_y=40, width=16, height=16)
    b.max_depth = 4
    r = torchpt.render(b.build(), spp=8, settings=RenderSettings(tracer=TracerOptions(masked_shadows=masked_shadows)))
    assert torch.isfinite(r.color).all() and r.nonfinite_paths == 0


# -- closed convex emitters: faces turned away are never chosen ---------------------------------
def _cube_light_sampler(at=(0.0, 0.0, 5.0), rot=(10, 20, 30), scale=(2, 1, 3)):
    scene = _light_scene("cube", scale, at=at)
    return scene, LightSampler(scene)


def test_cube_light_is_one_culled_group_with_six_planes():
    _, lights = _cube_light_sampler()
    assert lights.culled_groups == 1 and lights.plane_n.shape == (1, 6, 3)
    # Every table row is a distribution, and a face facing nothing has probability 0.
    assert torch.allclose(lights.face_pmf.sum(-1), torch.ones(64, dtype=lights.face_pmf.dtype))


def test_culled_faces_face_the_point_and_sampling_stays_unbiased():
    scene, lights = _cube_light_sampler()
    acc = BruteForce.from_scene(scene)
    g = torch.Generator().manual_seed(3)
    n = 200_000
    o = torch.zeros(n, 3)
    ls = lights.sample(o, torch.rand(n, 3, generator=g))
    # Every sample lies on a face whose outward normal points towards o: none is occluded
    # by the cube itself, so no shadow ray is wasted.
    blocked = acc.any_hit(o, ls.direction, ls.distance * (1 - 1e-4))
    assert float(blocked.float().mean()) < 1e-3
    # Versus the power-only choice, which spends about half its samples on hidden faces.
    lights_all = LightSampler(scene)
    lights_all.culled_groups = 0
    ls_all = lights_all.sample(o, torch.rand(n, 3, generator=g))
    assert float(acc.any_hit(o, ls_all.direction, ls_all.distance * (1 - 1e-4)).float().mean()) > 0.3


def test_point_inside_a_closed_light_sees_every_face():
    # From the cube's centre every face is behind its plane: all are candidates, and the
    # irradiance through a hemisphere equals that by cosine sampling (pi * L).
    scene, lights = _cube_light_sampler(at=(0.0, 0.0, 0.0))
    g = torch.Generator().manual_seed(4)
    n = 200_000
    ls = lights.sample(torch.zeros(n, 3), torch.rand(n, 3, generator=g))
    assert torch.unique(ls.prim).numel() == 12
    E = (ls.radiance[:, 0] * ls.direction[:, 2].clamp_min(0) / ls.pdf.clamp_min(1e-30)).mean()
    assert abs(float(E) - math.pi * 3.0) < 0.02 * math.pi * 3.0


def _mesh_light(v, f):
    b = SceneBuilder()
    em = b.add_material("emitter", emission=[1, 1, 1])
    b.add_mesh(torch.as_tensor(v, dtype=torch.float64), torch.as_tensor(f), None, em)
    b.camera = Camera()
    return LightSampler(b.build())


def test_open_or_concave_emitters_are_not_culled():
    # An open box (a cube without its top): from above, inner faces are visible.
    from torchpt.geometry.primitives import unit_cube

    v, f = unit_cube()
    top = (v[f][:, :, 2] > 0.49).all(-1)
    assert _mesh_light(v, f[~top]).culled_groups == 0
    assert _mesh_light(v, f).culled_groups == 1
    # A closed but concave solid: the cube with its top pushed in to a pyramid-shaped dent.
    keep = f[~top]
    top_ring = [i for i in range(v.shape[0]) if v[i, 2] > 0.49]
    ring = sorted(top_ring, key=lambda i: math.atan2(float(v[i, 1]), float(v[i, 0])))
    dent = torch.cat([v, torch.tensor([[0.0, 0.0, 0.2]], dtype=v.dtype)])
    c = dent.shape[0] - 1
    tris = [[ring[k], ring[(k + 1) % 4], c] for k in range(4)]
    faces = torch.cat([keep, torch.tensor(tris)])
    assert _mesh_light(dent, faces).culled_groups == 0


def test_emissive_pbr_mesh_is_a_light_and_nee_agrees_with_naive():
    # An emissive glTF-style material (pbr with emission) both reflects and glows: it is
    # sampled like an emitter, and NEE stays unbiased against the naive tracer.
    b = SceneBuilder("glow")
    floor = b.add_material("diffuse", color=0.8)
    glow = b.add_material("pbr", color=[0.5, 0.5, 0.5], roughness=0.5, metallic=0.0, emission=[3.0, 2.0, 1.0])
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (6, 0.1, 6)), floor)
    b.add_cube(trs((0, 2.0, 0), (20, 10, 0), (0.6, 0.6, 0.6)), glow)
    b.camera = Camera(eye=(0, 2, 5), lookat=(0, 0, 0), width=16, height=16, fov_y=60)
    b.max_depth = 3
    scene = b.build()
    lights = LightSampler(scene)
    assert lights.num_lights == 12 and lights.culled_groups == 1
    naive = torchpt.render(scene, spp=256, seed=1, settings=RenderSettings(integrator="naive"))
    nee = torchpt.render(scene, spp=64, seed=2, settings=RenderSettings(integrator="nee"))
    z = _block_z(naive, nee, block=8)
    assert float(z.max()) < 3.5, z
    # per sample (variance is of the mean); without light sampling the two would be equal
    assert float(nee.variance.mean()) * 64 < 0.75 * float(naive.variance.mean()) * 256


def test_alias_table_samples_its_pmf_exactly():
    from torchpt.lights import alias_table

    g = torch.Generator().manual_seed(3)
    for p in (torch.rand(7, generator=g, dtype=torch.float64), torch.tensor([0.5, 0.5]),
              torch.tensor([0.0, 0.25, 0.0, 0.75]), torch.tensor([1e-9, 1.0, 2.0])):
        p = p / p.sum()
        prob, alias, pmf = alias_table(p)
        K = p.shape[0]
        # mass each outcome gets: its own columns' kept share plus the others' aliased share
        mass = torch.zeros(K, dtype=torch.float64)
        for k in range(K):
            mass[k] += prob[k] / K
            mass[alias[k]] += (1 - prob[k]) / K
        torch.testing.assert_close(mass, pmf, rtol=0, atol=1e-15)
        assert (pmf - p).abs().max() <= 2.0**-20 and ((pmf > 0) == (p > 0)).all()


def test_image_is_continuous_in_the_light_emission_for_a_fixed_seed():
    # The cube light's faces sit exactly on alias-table boundaries: a table rebuilt from
    # powers a rounding off must sample the same faces.
    scene = cornell(16, 16)
    em = scene.materials.emission
    li = int((em.sum(-1) > 0).nonzero()[0])
    base = em[li].clone()
    images = []
    for scale in (1.0, 1.00002, 0.99998):
        with torch.no_grad():
            em[li] = base * scale
        images.append(torchpt.render(scene, spp=2).color / scale)
    for img in images[1:]:
        torch.testing.assert_close(img, images[0], rtol=1e-5, atol=1e-5)
