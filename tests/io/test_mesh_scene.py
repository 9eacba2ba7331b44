"""Scenes with imported meshes: the file's own materials in YAML and .txt, warnings, renders."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

import torchpt
from mesh_fixtures import quad_obj, textured_gltf, write_png
from torchpt.config import RenderSettings
from torchpt.errors import SceneError
from torchpt.geometry.transforms import scaling
from torchpt.io.loaders import load_scene
from torchpt.materials.registry import MATERIAL_TYPES
from torchpt.scene_builder import SceneBuilder

KIND = {name: mt.kind for name, mt in MATERIAL_TYPES.items()}
MTL = """newmtl red
Kd 0.9 0.05 0.05
newmtl shiny
Kd 0.2 0.3 0.4
Ks 0.5 0.5 0.5
Ns 98
map_Kd tex.png
"""
# A material with three approximations: one warning that names all of them.
MTL_APPROX = MTL.replace("newmtl shiny\n", "newmtl shiny\nd 0.5\nmap_Ks spec.png\n")
CAMERA = "camera: {eye: [0.5, 0.5, 1], lookat: [0.5, 0.5, 0], fov_y: 40, resolution: [16, 16]}\n"


def yaml_scene(folder: Path, objects: str, materials: str = "", extra: str = "") -> Path:
    p = folder / "scene.yaml"
    p.write_text(CAMERA + "render: {spp: 2, depth: 3}\n" + (f"materials:\n{materials}" if materials else "")
                 + "objects:\n" + objects + extra)
    return p


def load_recording(path):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        scene = load_scene(path)
    return scene, [str(x.message) for x in w]


def faces_by_centre(scene):
    """Material ids of the triangles of the first object, keyed by region (red, shiny, bare);
    of the instanced mesh when the scene instances its mesh."""
    if scene.instances is not None:
        c, mat = scene.instances.vertices.mean(1), scene.instances.face_material
    else:
        tri = scene.triangles
        first = tri.object == 0
        c = tri.vertices[first].mean(1)
        mat = tri.material[first]
    return {"red": mat[(c[:, 0] < 1) & (c[:, 1] < 1)].unique().tolist(), "shiny": mat[c[:, 0] > 1].unique().tolist(),
            "bare": mat[c[:, 1] > 1].unique().tolist()}


# -- YAML ----------------------------------------------------------------------------------------
class TestYaml:
    def test_from_file_and_omitted_material(self, tmp_path):
        write_png(tmp_path / "tex.png", [[[1, 1, 1]]])
        quad_obj(tmp_path, MTL)
        p = yaml_scene(tmp_path, "  - {type: mesh, file: quads.obj}\n"
                                 "  - {type: mesh, file: quads.obj, material: from_file, translate: [0, 0, -3]}\n",
                       materials="  white: {type: diffuse, color: 1}\n")
        s, messages = load_recording(p)
        assert messages == []
        assert s.materials.names == ["white", "quads.obj:default", "quads.obj:red", "quads.obj:shiny"]
        assert s.materials.kind.tolist() == [KIND["diffuse"], KIND["diffuse"], KIND["diffuse"], KIND["pbr"]]
        assert faces_by_centre(s) == {"red": [2], "shiny": [3], "bare": [1]}
        # The file twice, both with its own materials: one mesh, two instances keeping them.
        assert s.triangles is None and s.instances.material.tolist() == [-1, -1]
        assert torch.allclose(s.materials.base_color[2], torch.tensor([0.9, 0.05, 0.05]))
        assert s.materials.roughness[3].item() == pytest.approx((2 / 100) ** 0.25)
        assert s.materials.tex_base_color.tolist() == [-1, -1, -1, 0] and len(s.textures) == 1
        assert s.info["textures"] == {3: {"base_color": tmp_path / "tex.png"}}

    def test_scene_material_overrides_and_never_reads_the_library(self, tmp_path):
        quad_obj(tmp_path, MTL_APPROX.replace("Kd 0.9", "Kd x"))  # broken library, missing texture
        (tmp_path / "quads.mtl").unlink()
        p = yaml_scene(tmp_path, "  - {type: mesh, file: quads.obj, material: white}\n",
                       materials="  white: {type: diffuse, color: 1}\n")
        s, messages = load_recording(p)
        assert messages == [] and s.materials.names == ["white"] and s.triangles.material.eq(0).all()

    def test_one_warning_per_approximated_material(self, tmp_path):
        write_png(tmp_path / "tex.png", [[[1, 1, 1]]])
        quad_obj(tmp_path, MTL_APPROX, extra="usemtl ghost\nf 1/1/1 2/2/1 3/3/1\n")
        p = yaml_scene(tmp_path, "  - {type: mesh, file: quads.obj}\n"
                                 "  - {type: mesh, file: quads.obj, translate: [0, 0, -3]}\n")
        s, messages = load_recording(p)
        shiny = [m for m in messages if "material 'shiny'" in m]
        ghost = [m for m in messages if "'ghost' not defined in quads.mtl" in m]
        assert len(shiny) == 1 and len(ghost) == 1 and len(messages) == 2, messages
        assert str(tmp_path / "quads.obj") in shiny[0] and "(as pbr)" in shiny[0]
        assert "d 0.5 (alpha transparency)" in shiny[0] and "map_ks ignored" in shiny[0]

    def test_missing_texture_names_it(self, tmp_path):
        quad_obj(tmp_path, MTL)
        p = yaml_scene(tmp_path, "  - {type: mesh, file: quads.obj}\n")
        with pytest.raises(SceneError, match="cannot use the materials of 'quads.obj': .*material 'shiny': "
                                             "texture file not found: .*tex.png") as info:
            load_scene(p)
        assert info.value.path == str(p) and info.value.line == 4

    def test_missing_library_is_an_error_only_with_file_materials(self, tmp_path):
        quad_obj(tmp_path, None)
        p = yaml_scene(tmp_path, "  - {type: mesh, file: quads.obj, material: from_file}\n")
        with pytest.raises(SceneError, match="material library not found: .*quads.mtl"):
            load_scene(p)

    def test_corrupt_embedded_texture(self, tmp_path):
        p = textured_gltf(tmp_path, glb=True)
        data = bytearray(p.read_bytes())
        at = data.find(b"\x89PNG")
        data[at:at + 16] = b"\0" * 16
        p.write_bytes(bytes(data))
        with pytest.raises(SceneError, match=r"cannot use texture .*model.glb: images\[0\]"):
            load_scene(yaml_scene(tmp_path, "  - {type: mesh, file: model.glb}\n"))

    @pytest.mark.parametrize("objects, materials, snippet", [
        ("  - {type: mesh, file: box.ply}\n", "", "has no materials of its own"),
        ("  - {type: cube, material: from_file}\n", "", "only for meshes"),
        ("  - {type: sphere}\n", "", "lacks 'material'"),
        ("  - {type: mesh, file: box.ply, material: white}\n", "  from_file: {type: diffuse}\n", "reserved"),
    ])
    def test_errors(self, tmp_path, objects, materials, snippet):
        trimesh = pytest.importorskip("trimesh")
        trimesh.creation.box().export(str(tmp_path / "box.ply"))
        with pytest.raises(SceneError, match=snippet):
            load_scene(yaml_scene(tmp_path, objects, materials))

    def test_whole_gltf_scene_is_one_object(self, tmp_path):
        textured_gltf(tmp_path, glb=True)
        p = yaml_scene(tmp_path, "  - {type: mesh, file: model.glb, name: model, scale: 0.1}\n")
        s, messages = load_recording(p)
        assert messages == [] and s.objects.names == ["model"] and len(s.triangles) == 3
        assert s.materials.names == ["model.glb:painted", "model.glb:glass"]
        assert s.materials.kind.tolist() == [KIND["pbr"], KIND["dielectric"]]
        assert torch.allclose(s.materials.emission[0], torch.tensor([4.0, 2.0, 0.0]))
        m = s.materials
        assert m.tex_base_color[0] >= 0 and m.tex_normal[0] >= 0 and m.tex_roughness_metallic[0] >= 0
        assert m.tex_normal[0] == m.tex_roughness_metallic[0]  # one image in two data slots is loaded once
        # base colour: sRGB-decoded; the metallic-roughness map (0, 0.5, 1) stays linear
        rm = s.textures.images[int(m.tex_roughness_metallic[0])]
        assert rm[0, 0, 1].item() == pytest.approx(128 / 255, abs=1e-6)
        # the file's tangent (1, 0, 0), rotated by the node's 90 degrees about z
        assert torch.allclose(s.triangles.tangents[0, :, :3], torch.tensor([0, 1, 0.0]), atol=1e-6)
        # world = trs(scale 0.1) applied after the file's node transform
        assert torch.allclose(s.triangles.vertices[0, 1], torch.tensor([1.0, 0.2, 1.0]), atol=1e-6)


# -- .txt ------------------------------------------------------------------------------------------
TXT_HEAD = ("MATERIAL 0\nRGB 1 1 1\nSPECEX 0\nSPECRGB 1 1 1\nREFL 0\nREFR 0\nREFRIOR 0\nEMITTANCE 0\n\n"
            "CAMERA\nRES 16 16\nFOVY 20\nITERATIONS 2\nDEPTH 3\nFILE t\nEYE 0.5 0.5 1\nLOOKAT 0.5 0.5 0\nUP 0 1 0\n\n")


def txt_scene(folder: Path, object_lines: str) -> Path:
    p = folder / "scene.txt"
    p.write_text(TXT_HEAD + "OBJECT 0\nmesh quads.obj\nmaterial 0\nTRANS 0 0 0\nROTAT 0 0 0\nSCALE 1 1 1\n"
                 + object_lines)
    return p


class TestTxt:
    def test_filematerials(self, tmp_path):
        write_png(tmp_path / "tex.png", [[[1, 1, 1]]])
        quad_obj(tmp_path, MTL)
        s, messages = load_recording(txt_scene(tmp_path, "FILEMATERIALS\n"))
        assert messages == []
        assert s.materials.names == ["material0", "quads.obj:red", "quads.obj:shiny"]
        assert faces_by_centre(s) == {"red": [1], "shiny": [2], "bare": [0]}  # `material 0` covers the rest
        assert s.info["textures"] == {2: {"base_color": tmp_path / "tex.png"}}

    def test_without_filematerials_the_material_line_rules(self, tmp_path):
        quad_obj(tmp_path, None)
        s, messages = load_recording(txt_scene(tmp_path, ""))
        assert messages == [] and s.triangles.material.eq(0).all() and s.materials.names == ["material0"]

    @pytest.mark.parametrize("lines, line, snippet", [
        ("FILEMATERIALS 1\n", 26, "FILEMATERIALS expects 0 values"),
        ("FILEMATERIALS\n", 26, "cannot use the materials of 'quads.obj': material library not found"),
    ])
    def test_errors(self, tmp_path, lines, line, snippet):
        quad_obj(tmp_path, None)
        with pytest.raises(SceneError, match=snippet) as info:
            load_scene(txt_scene(tmp_path, lines))
        assert info.value.line == line

    def test_filematerials_only_on_meshes(self, tmp_path):
        p = tmp_path / "scene.txt"
        p.write_text(TXT_HEAD + "OBJECT 0\ncube\nmaterial 0\nTRANS 0 0 0\nROTAT 0 0 0\nSCALE 1 1 1\nFILEMATERIALS\n")
        with pytest.raises(SceneError, match="FILEMATERIALS is only for mesh objects") as info:
            load_scene(p)
        assert info.value.line == 26


# -- degenerate triangles in a scene ---------------------------------------------------------------
def test_degenerate_triangles_counted_per_object_and_never_nan(tmp_path):
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 0 0\nv nan 0 0\n"
                                      "f 1 2 4\nf 1 4 3\nf 1 2 5\nf 1 6 3\n")
    p = yaml_scene(tmp_path, "  - {type: mesh, file: bad.obj, material: white}\n"
                             "  - {type: mesh, file: bad.obj, material: white, translate: [0, 0, -1]}\n",
                   materials="  white: {type: diffuse, color: 0.8}\n", extra="background: {color: [1, 1, 1]}\n")
    s, messages = load_recording(p)
    assert messages == [f"{tmp_path / 'bad.obj'}: dropped 2 degenerate triangle(s) (zero area or non-finite vertices)"]
    assert s.info["dropped_triangles"] == 4 and s.triangles is None  # the file twice: instanced
    assert len(s.instances.face_material) == 2 and s.instances.num_prims == 4
    assert torch.isfinite(s.instances.vertices).all()
    out = torchpt.render(s, spp=2, settings=RenderSettings(max_depth=3, seed=0)).color
    assert torch.isfinite(out).all()


# -- renders -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("material, red", [("from_file", True), ("white", False)])
def test_red_kd_renders_red(tmp_path, material, red):
    """A red MTL material makes the image red; the scene's white override does not."""
    write_png(tmp_path / "tex.png", [[[1, 1, 1]]])
    quad_obj(tmp_path, MTL)
    p = yaml_scene(tmp_path, f"  - {{type: mesh, file: quads.obj, material: {material}}}\n",
                   materials="  white: {type: diffuse, color: 0.9}\n", extra="background: {color: [1, 1, 1]}\n")
    s = load_scene(p)
    out = torchpt.render(s, spp=2, settings=RenderSettings(max_depth=3, seed=0)).color
    assert out.shape == (16, 16, 3) and torch.isfinite(out).all()
    r, g, b = out.mean((0, 1)).tolist()
    assert (r > 4 * g and r > 4 * b) == red, (r, g, b)


def test_textured_gltf_renders(tmp_path):
    textured_gltf(tmp_path)
    p = yaml_scene(tmp_path, "  - {type: mesh, file: model.gltf, scale: 0.1, translate: [0, 0, -2]}\n",
                   extra="background: {color: [0.5, 0.5, 0.5]}\n")
    s = load_scene(p)
    s.camera.eye, s.camera.lookat = (0.8, 0.1, 2.0), (0.8, 0.1, -1.0)
    out = torchpt.render(s, spp=2, settings=RenderSettings(max_depth=4, seed=0)).color
    assert torch.isfinite(out).all() and out.mean() > 0


# -- file tangents in the scene builder ----------------------------------------------------------------
def test_builder_file_tangents_follow_a_mirroring_transform():
    b = SceneBuilder()
    mid = b.add_material("diffuse")
    v = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]], dtype=torch.float64)
    uvs = v[:, :2].clone()
    tangents = torch.tensor([[0, 1, 0, 1.0], [0, 1, 0, 1.0], [float("nan")] * 4], dtype=torch.float64)
    b.add_mesh(v, torch.tensor([[0, 1, 2]]), scaling([1, -2, 1]), mid, uvs=uvs, tangents=tangents)
    t = b.build().triangles.tangents[0]
    # corners 0, 1: the file's (0, 1, 0) mapped by diag(1, -2, 1) -> (0, -1, 0); the mirror flips the sign
    assert torch.allclose(t[:2], torch.tensor([0, -1, 0, -1.0]))
    # corner 2 has no file tangent: computed from the UVs, dP/du = (1, 0, 0)
    assert torch.allclose(t[2, :3], torch.tensor([1.0, 0, 0]))


# -- instancing ---------------------------------------------------------------------------------------
class TestInstancing:
    """A mesh file used several times is stored once and instanced (``docs/scenes.md``)."""

    def test_yaml_same_file_twice_and_once(self, tmp_path):
        quad_obj(tmp_path, None)
        p = yaml_scene(tmp_path, "  - {type: mesh, file: quads.obj, material: white, name: a}\n"
                                 "  - {type: mesh, file: quads.obj, material: grey, translate: [0, 0, -3], name: b}\n"
                                 "  - {type: mesh, file: quads.obj, material: white, scale: [1, 2, 1], name: c}\n"
                                 "  - {type: cube, material: white}\n",
                       materials="  white: {type: diffuse, color: 1}\n  grey: {type: diffuse, color: 0.5}\n")
        s = load_scene(p)
        n = len(s.instances.face_material)
        assert s.info["instances"] == {"meshes": 1, "instances": 3, "triangles_stored": n, "triangles_placed": 3 * n,
                                       "names": ["a", "b", "c"]}
        assert s.instances.material.tolist() == [0, 1, 0] and len(s.triangles) == 12  # the cube stays flat
        out = torchpt.render(s, spp=1, settings=RenderSettings(max_depth=2, seed=0)).color
        assert torch.isfinite(out).all()
        once = load_scene(yaml_scene(tmp_path, "  - {type: mesh, file: quads.obj, material: white}\n",
                                     materials="  white: {type: diffuse, color: 1}\n"))
        assert once.instances is None and "instances" not in once.info

    def test_txt_same_file_twice(self, tmp_path):
        quad_obj(tmp_path, None)
        p = txt_scene(tmp_path, "\nOBJECT 1\nmesh quads.obj\nmaterial 0\nTRANS 0 0 -2\nROTAT 0 45 0\nSCALE 1 1 1\n")
        s = load_scene(p)
        assert len(s.instances) == 2 and s.triangles is None
        assert s.instances.names == ["object0:quads.obj", "object1:quads.obj"]

    def test_emissive_uses_stay_flat(self, tmp_path):
        quad_obj(tmp_path, None)
        p = yaml_scene(tmp_path, "  - {type: mesh, file: quads.obj, material: lamp}\n"
                                 "  - {type: mesh, file: quads.obj, material: lamp, translate: [0, 0, -3]}\n",
                       materials="  lamp: {type: emitter, emission: 2}\n")
        s = load_scene(p)
        assert s.instances is None and len(s.objects) == 2  # light sampling reads world triangles

    @pytest.mark.parametrize("glb", [False, True])
    def test_gltf_scene_as_one_object_twice(self, tmp_path, glb):
        path = textured_gltf(tmp_path, glb=glb)
        uses = (f"  - {{type: mesh, file: {path.name}, scale: 0.1, material: MAT}}\n"
                f"  - {{type: mesh, file: {path.name}, scale: 0.1, translate: [0, 0, -2], material: MAT}}\n")
        white = "  white: {type: diffuse, color: 1}\n"
        s = load_scene(yaml_scene(tmp_path, uses.replace("MAT", "white"), materials=white))
        assert len(s.instances) == 2 and s.instances.material.tolist() == [0, 0] and s.triangles is None
        # Its own materials include an emissive one ('painted'): flattened, for light sampling.
        s = load_scene(yaml_scene(tmp_path, uses.replace("MAT", "from_file"), materials=white))
        assert s.instances is None and len(s.objects) == 2
