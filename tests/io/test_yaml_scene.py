"""The native YAML format: strict keys with lines, and equality with the .txt twins."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

from torchpt.errors import SceneError
from torchpt.io.loaders import BUILTIN_DIR, load_scene
from torchpt.io.txt_scene import load_txt_scene
from torchpt.io.yaml_scene import load_yaml_scene

DATA = Path(__file__).resolve().parents[1] / "data"


def assert_same_scene(a, b, *, camera_framing_only: bool = False) -> None:
    assert torch.equal(a.triangles.vertices, b.triangles.vertices)
    assert torch.equal(a.triangles.material, b.triangles.material)
    assert torch.equal(a.objects.count, b.objects.count)
    assert (a.spheres is None) == (b.spheres is None)
    if a.spheres is not None:
        assert torch.equal(a.spheres.to_world, b.spheres.to_world)
        assert torch.equal(a.spheres.material, b.spheres.material)
    for col in ("kind", "base_color", "specular_color", "emission", "ior", "p_reflect", "p_refract"):
        assert torch.equal(getattr(a.materials, col), getattr(b.materials, col)), col
    for f in ("eye", "lookat", "up", "fov_y", "aperture", "focal_distance"):
        assert getattr(a.camera, f) == getattr(b.camera, f), f
    assert a.camera.width / a.camera.height == b.camera.width / b.camera.height


@pytest.mark.parametrize("builtin, txt", [("cornell", "cornell.txt"), ("cornell-spheres", "cornell_spheres.txt")])
def test_builtin_equals_txt(shared, builtin, txt):
    y = load_scene(builtin)
    t = load_txt_scene(shared / "scenes" / txt)
    assert_same_scene(y, t)
    assert (y.camera.width, y.camera.height, y.spp, y.max_depth) == (384, 384, 32, 8)
    assert y.name == builtin


def test_tiny_yaml_equals_tiny_txt():
    y = load_yaml_scene(DATA / "tiny.yaml")
    t = load_txt_scene(DATA / "tiny.txt")
    assert_same_scene(y, t)
    assert (y.camera.width, y.camera.height, y.spp, y.max_depth, y.name) == (64, 48, 4, 3, "tiny")


def test_defaults_scalar_scale_and_names(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("materials:\n  m: {type: diffuse}\nobjects:\n  - {type: sphere, material: m, scale: 2}\n"
                 "  - {type: cube, material: m, name: box}\n")
    s = load_yaml_scene(p)
    assert s.name == "s" and s.spp == 16 and s.max_depth == 8 and s.camera.fov_y == 90.0
    assert torch.allclose(s.spheres.to_world[0], torch.tensor([[2.0, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0]]))
    assert s.objects.names == ["box"] and s.materials.names == ["m"]


def test_mesh_textures_background(tmp_path, shared):
    import numpy as np

    from torchpt.io.images import write_image
    write_image(tmp_path / "wood.png", np.full((2, 2, 3), 0.5, dtype=np.float32))
    bunny = shared / "assets" / "bunny.obj"
    p = tmp_path / "s.yaml"
    p.write_text(f"materials:\n  m: {{type: diffuse, textures: {{base_color: wood.png}}}}\n"
                 f"objects:\n  - {{type: mesh, file: '{bunny}', material: m, rotate: [0, 20, 0], scale: 0.5}}\n"
                 "background: {image: wood.png}\n")
    s = load_yaml_scene(p)
    assert len(s.triangles) == 3674
    assert s.info["textures"] == {0: {"base_color": tmp_path / "wood.png"}}
    assert s.info["background"] == {"image": tmp_path / "wood.png"}
    assert s.materials.tex_base_color.tolist() == [0] and s.background.image.shape == (2, 2, 3)


def test_constant_background_and_pbr(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("materials:\n  m: {type: pbr, color: [0.9, 0.5, 0.1], metallic: 1, roughness: 0.3}\n"
                 "objects:\n  - {type: sphere, material: m}\nbackground: {color: [1, 2, 3], scale: 0.5}\n")
    s = load_yaml_scene(p)
    assert s.background.is_constant and s.background.color.tolist() == [0.5, 1.0, 1.5]
    assert s.materials.metallic.tolist() == [1.0] and s.materials.roughness[0].item() == pytest.approx(0.3)
    p.write_text("materials:\n  m: {type: diffuse}\nobjects:\n  - {type: sphere, material: m}\n"
                 "background: {scale: 2}\n")
    with pytest.raises(SceneError, match="exactly one of"):
        load_yaml_scene(p)



@pytest.mark.parametrize("color, scale, line, message", [
    ("[0.5, 0.5, 0.5]", "abc", 7, "background.scale must be a number, got 'abc'"),
    ("[0.5, 0.5, 0.5]", "-1", 7, "background.scale must be >= 0, got -1"),
    ("[0.5, 0.5, 0.5]", "[1, 2]", 7, "background.scale must be a list of 3 numbers, got 2 values"),
    ("abc", "1", 6, "background.color must be a number, got 'abc'"),
    ("[1, .nan, 1]", "1", 6, "background.color must be finite, got nan"),
])
def test_bad_background_value_names_the_key_and_the_value(tmp_path, color, scale, line, message):
    p = tmp_path / "s.yaml"
    p.write_text("materials:\n  m: {type: diffuse}\nobjects:\n  - {type: sphere, material: m}\n"
                 f"background:\n  color: {color}\n  scale: {scale}\n")
    with pytest.raises(SceneError) as e:
        load_yaml_scene(p)
    assert str(e.value) == f"{p}:{line}: {message}"


def test_background_scale_may_be_a_number_or_rgb(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("materials:\n  m: {type: diffuse}\nobjects:\n  - {type: sphere, material: m}\n"
                 "background: {color: 0.5, scale: [1, 2, 4]}\n")
    assert load_yaml_scene(p).background.color.tolist() == [0.5, 1.0, 2.0]

BAD_YAML = [
    ("unknown_top_key.yaml", 9, "unknown key 'rendr'"),
    ("unknown_camera_key.yaml", 7, "unknown key 'fovy'"),
    ("unknown_object_key.yaml", 22, "unknown key 'translat'"),
    ("unknown_material_param.yaml", 18, "unknown parameter 'colour'"),
    ("bad_color.yaml", 18, "reflectance"),
    ("undefined_material.yaml", 25, "material 'gray' is not defined"),
    ("bad_vector.yaml", 22, "list of 3 numbers"),
    ("fov_range.yaml", 7, "field of view"),
    ("bad_syntax.yaml", 16, "invalid YAML"),
    ("bool_value.yaml", 10, "must be an integer"),
    ("unknown_type.yaml", 24, "must be one of cube, sphere, mesh"),
]


@pytest.mark.parametrize("name, line, snippet", BAD_YAML, ids=[b[0] for b in BAD_YAML])
def test_bad_yaml(name, line, snippet):
    path = DATA / "bad" / name
    with pytest.raises(SceneError) as info:
        load_yaml_scene(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}:{line}: ") and snippet in msg and name in msg


def test_every_bad_yaml_is_in_the_table():
    assert {p.name for p in (DATA / "bad").glob("*.yaml")} == {b[0] for b in BAD_YAML}


@pytest.mark.parametrize("text, line, snippet", [
    ("materials:\n  m: {type: diffuse}\n  m: {type: mirror}\nobjects: [{type: cube, material: m}]\n", 3, "duplicate"),
    ("materials:\n  m: {type: glass}\nobjects: [{type: cube, material: m}]\n", 2, "unknown material type"),
    ("materials: {m: {type: diffuse}}\nobjects:\n  - {type: cube, material: m, file: x.obj}\n", 3, "only for type mesh"),
    ("materials: {m: {type: diffuse}}\nobjects:\n  - {type: mesh, material: m, file: nope.obj}\n", 3, "not found"),
    ("materials: {m: {type: diffuse}}\nobjects:\n  - {type: sphere, material: m, scale: 0}\n", 3, "singular"),
    ("materials: {m: {type: diffuse}}\nobjects:\n  - {type: cube, material: m, scale: [1, 0, 1]}\n", 3,
     "cube transform is singular"),
    ("materials: {m: {type: diffuse}}\n", 1, "lacks 'objects'"),
    ("- just\n- a list\n", 1, "must be a mapping"),
    ("materials: {m: {type: diffuse}}\nobjects: []\n", 2, "non-empty list"),
    ("render: {spp: 0}\nmaterials: {m: {type: diffuse}}\nobjects: [{type: cube, material: m}]\n", 1,
     "render.spp must lie in [1, 2**32], got 0"),
    ("render: {spp: 4294967297}\nmaterials: {m: {type: diffuse}}\nobjects: [{type: cube, material: m}]\n", 1,
     "render.spp must lie in [1, 2**32], got 4294967297"),
    ("materials:\n  m:\n    type: mixture\n    p_reflect: 0.7\n    p_refract: 0.7\n"
     "objects: [{type: cube, material: m}]\n", 3, "must not exceed 1"),
])
def test_bad_yaml_inline(tmp_path, text, line, snippet):
    p = tmp_path / "inline.yaml"
    p.write_text(text)
    with pytest.raises(SceneError) as info:
        load_yaml_scene(p)
    assert str(info.value).startswith(f"{p}:{line}: ") and snippet in str(info.value)


def test_malformed_yaml_is_one_line_naming_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("camera:\n  eye: [0, 0, 5]\n  fov_y: 3: 4\n")
    with pytest.raises(SceneError) as info:
        load_yaml_scene(p)
    assert str(info.value) == f"{p}:3: invalid YAML: mapping values are not allowed in this context"


def test_empty_yaml(tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text("# nothing\n")
    with pytest.raises(SceneError, match="empty"):
        load_yaml_scene(p)


def test_builtins_load_without_warnings():
    for f in BUILTIN_DIR.glob("*.yaml"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            load_yaml_scene(f)
