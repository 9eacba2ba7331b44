"""Replayed gradients (torchpt.gradients) against plain autograd on the same seeds.

Both differentiate the same estimator of the same paths, so they agree to float
rounding: in float64, to ~1e-10 relative. Every material type, every texture slot,
emission and the environment map take part."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import torchpt
from scenes_for_tests import trs
from torchpt.config import RenderSettings
from torchpt.options import TracerOptions
from torchpt.environment import Environment
from torchpt.errors import ConfigError
from torchpt.gradients import differentiable_tensors, substitute
from torchpt.camera import Camera
from torchpt.scene_builder import SceneBuilder


def _checker(n: int, a, b) -> torch.Tensor:
    i = torch.arange(n)
    mask = ((i[:, None] + i[None, :]) % 2 == 0)[..., None]
    return torch.where(mask, torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32))


def every_material_scene(width=8, height=6, depth=4, env=True):
    """A floor and a row of spheres, one of each material type, an emitting cube with an
    emission texture, textures in every slot, and (``env``) a lat-long sky."""
    b = SceneBuilder("every-material")
    floor = b.add_material("diffuse", "floor", color=0.7)
    b.set_texture(floor, "base_color", _checker(4, [0.9, 0.6, 0.3], [0.2, 0.4, 0.8]))
    b.set_texture(floor, "normal", _checker(4, [0.6, 0.5, 0.9], [0.4, 0.5, 0.9]))
    mats = [b.add_material("mirror", "mirror", color=[0.9, 0.8, 0.7]),
            b.add_material("dielectric", "glass", ior=1.4),
            b.add_material("mixture", "mix", color=[0.6, 0.3, 0.2], p_reflect=0.3, p_refract=0.2),
            b.add_material("pbr", "pbr", color=[0.8, 0.5, 0.2], roughness=0.4, metallic=0.5, emission=0.3),
            b.add_material("rough_dielectric", "frosted", ior=1.5, roughness=0.3)]
    b.set_texture(mats[3], "roughness_metallic", _checker(4, [1.0, 0.9, 0.6], [1.0, 0.5, 1.0]))
    light = b.add_material("emitter", "light", emission=[4.0, 3.5, 3.0])
    b.set_texture(light, "emission", _checker(2, [1.0, 1.0, 1.0], [0.5, 0.7, 0.9]))
    b.add_cube(trs((0, 0, 0), (0, 0, 0), (12, 0.1, 12)), floor)
    for i, m in enumerate(mats):
        b.add_sphere(trs((-4 + 2 * i, 1, 0), (0, 0, 0), (1.6, 1.6, 1.6)), m)
    b.add_cube(trs((0, 5, 2), (20, 0, 10), (3, 0.2, 3)), light)
    if env:
        b.background = Environment.from_image(_checker(8, [0.6, 0.7, 0.9], [0.1, 0.1, 0.2]))
    b.camera = Camera(eye=(0, 3, 8), lookat=(0, 1, 0), fov_y=60, width=width, height=height)
    b.max_depth = depth
    return b.build().to("cpu", torch.float64)


def _with_grads(scene, names=None):
    """The scene's parameters (all of ``scene.parameters()`` or ``names``) as fresh leaves."""
    params = scene.parameters()
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in params.items()
              if names is None or k in names}
    scene = substitute(scene, {id(params[k]): v for k, v in leaves.items()})
    return scene, leaves


def _loss(color: torch.Tensor) -> torch.Tensor:
    # Not linear in the image, so dL/dI differs per pixel and channel.
    w = torch.linspace(0.5, 1.5, color.numel(), dtype=color.dtype, device=color.device).reshape(color.shape)
    return (w * color * color).sum()


def _gradients(scene, mode: str, names=None, spp=4, **settings):
    scene, leaves = _with_grads(scene, names)
    s = RenderSettings(seed=5, batch_spp=2, gradients=mode, **settings)
    result = torchpt.render(scene, spp=spp, settings=s)
    _loss(result.color).backward()
    return result, {k: v.grad for k, v in leaves.items()}


def _assert_same(a: dict, b: dict, rtol=1e-9):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] is not None and b[k] is not None, k
        scale = float(a[k].abs().max())
        assert scale > 0, f"{k}: no gradient at all, the test would not test it"
        err = float((a[k] - b[k]).abs().max())
        assert err <= rtol * scale + 1e-14, f"{k}: replay differs from autograd by {err:g} (scale {scale:g})"


@pytest.fixture(scope="module")
def scene():
    return every_material_scene()


class TestReplayMatchesAutograd:
    def test_every_material_texture_emission_and_sky(self, scene):
        ra, ga = _gradients(scene, "autograd")
        rr, gr = _gradients(scene, "replay")
        assert ra.settings["gradients"] == "autograd" and rr.settings["gradients"] == "replay"
        assert torch.equal(ra.color.detach(), rr.color.detach())
        # Every column each material type reads, each texture, the sky.
        assert {"materials.base_color", "materials.specular_color", "materials.emission", "materials.roughness",
                "materials.metallic", "textures.0", "textures.1", "textures.2", "textures.3",
                "background.image"} <= ga.keys()
        _assert_same(ga, gr)
        # Per material row: each type's own parameters are reached.
        names = list(scene.materials.names)
        for mat, column in (("mirror", "specular_color"), ("glass", "specular_color"), ("mix", "base_color"),
                            ("mix", "specular_color"), ("pbr", "roughness"), ("pbr", "metallic"),
                            ("pbr", "emission"), ("frosted", "roughness"), ("light", "emission"),
                            ("floor", "base_color")):
            assert float(ga[f"materials.{column}"][names.index(mat)].abs().max()) > 0, (mat, column)

    @pytest.mark.parametrize("mode", ["autograd", "replay"])
    def test_the_fixed_shape_loop_has_the_compacting_loops_gradient(self, scene, mode):
        """Every parameter, vertices and pose included: the masked loop also shades its
        finished and grazing rows, whose terms (a light sample's 1/cos at cos = 0) must
        not turn the gradient of the rows they are masked out of into NaN."""
        _, compact = _gradients(scene, mode)
        _, fixed = _gradients(scene, mode, tracer=TracerOptions(fixed_shapes=True))
        assert {"triangles.vertices", "camera.pose"} <= fixed.keys()
        for k, g in fixed.items():
            assert bool(torch.isfinite(g).all()), k
        _assert_same(compact, fixed, rtol=1e-7)

    def test_gradients_stay_finite_where_paths_graze(self):
        """Deeper paths through the glass and past the sphere light: rows at total
        internal reflection, on a light's cone edge or grazing a light must add a zero
        gradient, not NaN (√ and 1/cos at 0 have infinite derivatives)."""
        _, grads = _gradients(every_material_scene(width=48, height=36, depth=6), "autograd", spp=8)
        for k, g in grads.items():
            assert bool(torch.isfinite(g).all()), k

    @pytest.mark.parametrize("variant", [
        dict(russian_roulette=True, rr_depth=1),
        dict(integrator="naive", sampler="independent"),
        dict(sort_materials=False),
        dict(antialias=False),
    ], ids=["roulette", "naive", "masks", "first-hit-cache"])
    def test_path_decisions_replay_identically(self, scene, variant):
        names = {"materials.base_color", "materials.roughness", "textures.0"}
        _, ga = _gradients(scene, "autograd", names, spp=4, max_depth=3, **variant)
        _, gr = _gradients(scene, "replay", names, spp=4, max_depth=3, **variant)
        _assert_same(ga, gr)

    def test_default_is_replay_and_no_grad_renders_without_one(self, scene):
        s, leaves = _with_grads(scene, {"materials.base_color"})
        r = torchpt.render(s, spp=1, settings=RenderSettings(max_depth=2))
        assert r.settings["gradients"] == "replay" and r.color.requires_grad
        with torch.no_grad():
            r = torchpt.render(s, spp=1, settings=RenderSettings(max_depth=2))
        assert r.settings["gradients"] == "none" and not r.color.requires_grad

    def test_interrupted_render_replays_the_batches_it_kept(self, scene):
        def stop_after_first(done, total):
            raise KeyboardInterrupt

        out = {}
        for mode in ("autograd", "replay"):
            s, leaves = _with_grads(scene, {"materials.base_color"})
            r = torchpt.render(s, spp=6, settings=RenderSettings(seed=2, batch_spp=2, max_depth=3, gradients=mode),
                               progress=stop_after_first)
            assert r.interrupted and r.spp == 2
            _loss(r.color).backward()
            out[mode] = {"b": leaves["materials.base_color"].grad}
        _assert_same(out["autograd"], out["replay"])

    @pytest.mark.slow
    def test_tiled_render(self):
        # One sample of every pixel over the budget: each pass is split into tiles.
        b = SceneBuilder("tiles")
        m = b.add_material("diffuse", color=0.5)
        light = b.add_material("emitter", emission=3.0)
        b.add_cube(trs((0, 0, 0), (0, 0, 0), (8, 0.1, 8)), m)
        b.add_sphere(trs((0, 2, 0), (0, 0, 0), (1, 1, 1)), light)
        b.camera = Camera(eye=(0, 3, 5), lookat=(0, 0, 0), fov_y=70, width=130, height=128)
        b.max_depth = 2
        scene = b.build()
        from torchpt.api import plan_batches

        s = dict(memory_budget_mb=1, seed=1)
        assert len({p0 for _, _, p0, _ in plan_batches(130, 128, 2, RenderSettings(**s), "cpu")}) > 1
        out = {}
        for mode in ("autograd", "replay"):
            sc, leaves = _with_grads(scene, {"materials.base_color", "materials.emission"})
            r = torchpt.render(sc, spp=2, settings=RenderSettings(gradients=mode, **s))
            _loss(r.color).backward()
            out[mode] = {k: v.grad for k, v in leaves.items()}
        _assert_same(out["autograd"], out["replay"], rtol=1e-5)  # float32 scene


class TestReplayBatchBound:
    """A replayed render's batches (forward and backward alike) hold at most
    ``tracer.replay_paths`` paths whatever the spp, so a gradient step's peak memory is
    that of one bounded batch; a render without gradients keeps its own, larger batches."""

    def _rows(self, monkeypatch, scene, spp, grad, **settings):
        from torchpt.integrator import PathTracer

        rows = []
        trace = PathTracer.trace

        def counted(self, pixel, *args, **kwargs):
            rows.append((torch.is_grad_enabled(), int(pixel.shape[0])))
            return trace(self, pixel, *args, **kwargs)

        monkeypatch.setattr(PathTracer, "trace", counted)
        s = RenderSettings(seed=1, max_depth=2, **settings)
        if grad:
            s_, leaves = _with_grads(scene, {"materials.base_color"})
            torchpt.render(s_, spp=spp, settings=s).color.square().sum().backward()
            assert leaves["materials.base_color"].grad.abs().sum() > 0
        else:
            with torch.no_grad():
                torchpt.render(scene, spp=spp, settings=s)
        monkeypatch.undo()
        return rows

    def test_rows_per_batch_do_not_grow_with_the_spp(self, monkeypatch):
        from torchpt.options import TracerOptions

        scene = every_material_scene(width=4, height=3, depth=2)
        hw = scene.camera.width * scene.camera.height  # 12
        tracer = TracerOptions(replay_paths=30)  # two passes a batch
        for spp in (1, 2, 16):
            rows = self._rows(monkeypatch, scene, spp, True, tracer=tracer)
            forward = [n for g, n in rows if not g]
            replayed = [n for g, n in rows if g]
            assert sum(forward) == spp * hw and forward == replayed  # the same batches, traced again
            assert max(forward) == min(spp, 2) * hw
        # The default bound is one pass of 256²: this scene's whole render is one batch below it.
        assert max(n for _, n in self._rows(monkeypatch, scene, 16, True)) == 16 * hw
        plain = self._rows(monkeypatch, scene, 16, False, tracer=tracer)
        assert max(n for _, n in plain) > 30  # the bound is the replay's only

    def test_replay_paths_is_checked(self):
        from torchpt.config import RenderConfig, apply_override
        from torchpt.options import TracerOptions

        with pytest.raises(ConfigError, match="replay_paths"):
            TracerOptions(replay_paths=0)
        cfg = RenderConfig()
        apply_override(cfg, "render.tracer.replay_paths=4096")
        assert cfg.render.tracer.replay_paths == 4096


class TestSceneTensors:
    def test_differentiable_tensors_and_substitute(self, scene):
        s, leaves = _with_grads(scene, {"materials.base_color", "background.image", "textures.2"})
        found = differentiable_tensors(s)
        assert set(map(id, found.values())) == set(map(id, leaves.values()))
        assert "materials.base_color" in found and "background.image" in found
        new = torch.zeros_like(s.materials.base_color)
        t = substitute(s, {id(leaves["materials.base_color"]): new})
        assert t.materials.base_color is new and s.materials.base_color is leaves["materials.base_color"]
        assert t.textures is s.textures and t.background is s.background  # untouched parts are shared

    def test_gradients_key_is_strict(self):
        from torchpt.config import RenderConfig, apply_override

        with pytest.raises(ConfigError, match="gradients"):
            RenderSettings(gradients="adjoint").validate()
        cfg = RenderConfig()
        apply_override(cfg, "render.gradients=autograd")
        assert cfg.render.gradients == "autograd"
        with pytest.raises(ConfigError, match="gradients"):
            apply_override(cfg, "render.gradients=adjoint")
            cfg.render.validate()


def test_loss_of_denoised_render_reaches_scene_and_phis(scene):
    """loss(denoise(render(scene))): one graph into the material table and the φ's, the
    same gradients as with the render under plain autograd."""
    from torchpt.denoise import ATrous

    out = {}
    for mode in ("autograd", "replay"):
        s, leaves = _with_grads(dataclasses.replace(scene, background=None), {"materials.base_color"})
        r = torchpt.render(s, spp=2, settings=RenderSettings(seed=3, max_depth=3, gradients=mode))
        assert r.settings["gradients"] == mode
        model = ATrous(levels=2, backend="torch").double()
        aov = r.aovs
        to = lambda x: x.permute(2, 0, 1)[None]  # noqa: E731
        den = model(to(r.color), to(aov["normal"]), to(aov["position"]), to(aov["albedo"]))
        den.square().mean().backward()
        out[mode] = {"scene": leaves["materials.base_color"].grad, "phi_color": model.log_phi_color.grad,
                     "phi_normal": model.log_phi_normal.grad, "phi_position": model.log_phi_position.grad}
    _assert_same(out["autograd"], out["replay"])


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:`torch.jit.script_method` is deprecated:DeprecationWarning")
def test_compiled_replay_matches_autograd():
    """compile: true (its compiles take minutes on a CPU, hence slow). The
    forward renders with no graph and the replay under autograd, through separately
    compiled kernels, which may round differently from each other and from eager; the
    gradients still match plain autograd's (compiled too) to float rounding. Measured:
    equal to the bit on the CPU, ~1e-16 relative from eager's."""
    scene = every_material_scene(width=6, height=4, depth=3)
    names = {"materials.base_color", "materials.roughness", "textures.0", "background.image"}
    ra, ga = _gradients(scene, "autograd", names, spp=2, compile=True)
    rr, gr = _gradients(scene, "replay", names, spp=2, compile=True)
    _, ge = _gradients(scene, "autograd", names, spp=2)
    assert torch.allclose(ra.color.detach(), rr.color.detach(), rtol=1e-12, atol=1e-14)
    _assert_same(ga, gr)
    _assert_same(ge, gr)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_replay_matches_autograd_on_cuda():
    """float32 on the GPU: the same paths; the gradients differ by the order of the
    atomic additions that gather them (float rounding)."""
    scene = every_material_scene(width=32, height=24).to("cuda", torch.float32)
    ra, ga = _gradients(scene, "autograd", spp=8)
    rr, gr = _gradients(scene, "replay", spp=8)
    assert torch.allclose(ra.color.detach(), rr.color.detach(), rtol=1e-5, atol=1e-6)
    _assert_same(ga, gr, rtol=1e-4)
