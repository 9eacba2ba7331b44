"""The render-time check of the scene's differentiable numbers, and render()'s arguments."""

import warnings

import pytest
import torch

import torchpt
from torchpt.api import NonFiniteRadianceWarning
from torchpt.config import RenderSettings
from torchpt.errors import SceneError
from scenes_for_tests import cornell


@pytest.mark.parametrize("column, value, needle", [
    ("roughness", float("nan"), "materials.roughness"),
    ("roughness", -0.5, "materials.roughness"),
    ("metallic", float("nan"), "materials.metallic"),
    ("base_color", float("nan"), "materials.base_color"),
    ("emission", float("nan"), "materials.emission"),
    ("emission", float("inf"), "materials.emission"),
    ("emission", -1.0, "materials.emission"),
    ("emission", 3e38, "materials.emission"),  # finite, but the film's sums would overflow
])
def test_a_material_value_stepped_out_of_range_is_named_before_the_render(column, value, needle):
    scene = cornell(8, 8)
    row = 1 if column != "emission" else int((scene.materials.emission.sum(-1) > 0).nonzero()[0])
    with torch.no_grad():
        getattr(scene.materials, column)[row] = value
    with pytest.raises(SceneError, match=needle.replace(".", r"\.") + rf"\[{row}\]"):
        torchpt.render(scene, spp=1)


def test_a_non_finite_texture_is_named_before_the_render():
    from torchpt.scene_builder import SceneBuilder

    b = SceneBuilder()
    m = b.add_material("diffuse", color=0.5)
    b.set_texture(m, "base_color", torch.full((4, 4, 3), 0.5))
    b.add_sphere(torch.eye(4), m)
    light = b.add_material("emitter", emission=1.0)
    b.add_sphere(torch.tensor([[0.3, 0, 0, 0], [0, 0.3, 0, 2.0], [0, 0, 0.3, 0], [0, 0, 0, 1.0]]), light)
    scene = b.build()
    scene.camera.width = scene.camera.height = 8
    torchpt.render(scene, spp=1)  # fine as built
    with torch.no_grad():
        scene.textures.images[0][1, 2, 0] = float("nan")
    with pytest.raises(SceneError, match=r"textures\.0 has 1 value"):
        torchpt.render(scene, spp=1)


def test_radiance_past_the_films_range_is_named_before_the_render():
    """Emission x an emissive texture's brightest texel, and a background image x its
    scale, must stay within MAX_RADIANCE: at 3e38 two samples summed to an inf pixel."""
    from torchpt.environment import Environment
    from torchpt.scene_builder import SceneBuilder

    b = SceneBuilder()
    light = b.add_material("emitter", emission=2.0)
    b.set_texture(light, "emission", torch.full((2, 2, 3), 1.0))
    b.add_sphere(torch.eye(4), light)
    b.background = Environment.from_image(torch.full((2, 4, 3), 0.5), scale=2.0)
    scene = b.build()
    scene.camera.width = scene.camera.height = 8
    assert torch.isfinite(torchpt.render(scene, spp=2).color).all()  # fine as built
    with torch.no_grad():
        scene.textures.images[0][0, 1, 2] = 1e38
    with pytest.raises(SceneError, match=r"emission x emissive texture reaches 2e\+38 \(material 0, texture 0: <tensor>\)"):
        torchpt.render(scene, spp=2)
    with torch.no_grad():
        scene.textures.images[0][0, 1, 2] = 1.0
        scene.background.image[1, 3, 1] = 1e38
    with pytest.raises(SceneError, match=r"background\.image x scale reaches 2e\+38 \(channel G\)"):
        torchpt.render(scene, spp=2)
    with pytest.raises(ValueError, match=r"environment image sky\.exr: its brightest texel times the scale is 6e\+38"):
        Environment.from_image(torch.full((2, 4, 3), 3e38), scale=2.0, source="sky.exr")
    with pytest.raises(ValueError, match=r"environment colour \(1e\+16, 1e\+16, 1e\+16\); emitted radiance must be at most 1e\+15"):
        Environment.constant(1e16)


def test_ior_is_checked_only_where_a_material_uses_it():
    scene = cornell(8, 8, glass=True)
    torchpt.render(scene, spp=1)  # diffuse rows keep their placeholder ior
    glass = int((scene.materials.kind == 3).nonzero()[0])
    with torch.no_grad():
        scene.materials.ior[glass] = 0.0
    with pytest.raises(SceneError, match=rf"materials\.ior\[{glass}\].*> 0"):
        torchpt.render(scene, spp=1)


def test_render_checks_its_arguments():
    scene = cornell(8, 8)
    with pytest.raises(TypeError, match="scene must be a torchpt Scene"):
        torchpt.render("cornell", spp=1)
    with pytest.raises(TypeError, match="spp must be an int"):
        torchpt.render(scene, spp=2.5)
    a = torchpt.render(scene, settings={"spp": 2, "max_depth": 3})  # a mapping of RenderSettings fields
    b = torchpt.render(scene, settings=RenderSettings(spp=2, max_depth=3))
    assert torch.equal(a.color, b.color)
    from torchpt.errors import ConfigError
    with pytest.raises(ConfigError, match="sppp"):
        torchpt.render(scene, settings={"sppp": 2})


def test_dropped_non_finite_paths_are_a_warning(monkeypatch):
    scene = cornell(8, 8)
    from torchpt.film import Film

    add = Film.add

    def poisoned(self, batch, samples):  # one path's radiance turns NaN
        batch.radiance = batch.radiance.clone()
        batch.radiance[0, 0] = float("nan")
        return add(self, batch, samples)

    monkeypatch.setattr(Film, "add", poisoned)
    with pytest.warns(NonFiniteRadianceWarning, match="1 path"):
        r = torchpt.render(scene, spp=1)
    assert r.nonfinite_paths == 1 and torch.isfinite(r.color).all()
    monkeypatch.setattr(Film, "add", add)
    with warnings.catch_warnings():
        warnings.simplefilter("error", NonFiniteRadianceWarning)
        torchpt.render(scene, spp=1)
