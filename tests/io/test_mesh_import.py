"""Mesh import: OBJ + MTL, glTF / GLB, PLY and STL into MeshData with per-face materials."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from mesh_fixtures import QUAD, GltfWriter, quad_obj, textured_gltf, write_png
from torchpt.errors import SceneError
from torchpt.io.gltf import node_matrix
from torchpt.io.mesh import load_mesh
from torchpt.io.mtl import read_libraries, roughness_from_ns
from torchpt.textures import bilinear, height_to_normal, load_texture

MTL_TWO = """# two materials
newmtl red
Kd 1 0 0
map_Kd tex.png

newmtl shiny
Kd 0.2 0.3 0.4
Ks 0.5 0.5 0.5
Ns 98
norm normal.png
"""


def quiet_load(path):
    """load_mesh, failing on any warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return load_mesh(path)


def recorded(fn, *args):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out = fn(*args)
    return out, [str(x.message) for x in w]


# -- OBJ + MTL ---------------------------------------------------------------------------------

def assert_params(got: dict, want: dict) -> None:
    """Material parameters equal, key by key (pytest.approx takes no nested tuples)."""
    assert set(got) == set(want), (got, want)
    for k, v in want.items():
        assert got[k] == pytest.approx(v), (k, got[k], v)

class TestObjMtl:
    def test_two_materials_per_face(self, tmp_path):
        write_png(tmp_path / "tex.png", [[[1, 1, 1]]])
        write_png(tmp_path / "normal.png", [[[0.5, 0.5, 1]]])
        m = quiet_load(quad_obj(tmp_path, MTL_TWO))
        assert [x.name for x in m.materials] == ["red", "shiny"]
        centre = m.vertices[m.faces].mean(1)
        red = (centre[:, 0] < 1) & (centre[:, 1] < 1)
        shiny = centre[:, 0] > 1
        bare = centre[:, 1] > 1
        assert int(red.sum()) == int(shiny.sum()) == int(bare.sum()) == 2  # quads become two triangles
        assert m.material[red].eq(0).all() and m.material[shiny].eq(1).all() and m.material[bare].eq(-1).all()
        r, s = m.materials
        assert r.type == "diffuse" and r.params == {"color": (1.0, 0.0, 0.0)} and r.notes == ()
        assert r.textures["base_color"].path == tmp_path / "tex.png"
        assert s.type == "pbr" and s.params["metallic"] == 0.0 and s.params["color"] == (0.2, 0.3, 0.4)
        assert s.params["roughness"] == pytest.approx((2 / 100) ** 0.25)
        assert s.textures["normal"].path == tmp_path / "normal.png" and s.textures["normal"].height_scale is None
        assert m.default_material.type == "diffuse"
        assert m.uvs is not None and m.normals is not None

    @pytest.mark.parametrize("body, kind, params, note", [
        ("Ke 2 2 1\nKd 0 0 0", "emitter", {"emission": (2, 2, 1)}, None),
        ("Ke 1 1 1\nKd 0.5 0.5 0.5", "emitter", {"emission": (1, 1, 1)}, "Kd dropped"),
        ("illum 7\nNi 1.33", "dielectric", {"ior": 1.33, "color": (1, 1, 1)}, None),
        ("d 0.4\nNi 1.5", "dielectric", {"ior": 1.5}, "fully transparent"),
        ("illum 6", "dielectric", {"ior": 1.5}, "no Ni"),
        ("illum 4\nNi 1.5\nNs 10\nTf 0.9 1 0.9", "rough_dielectric",
         {"ior": 1.5, "roughness": (2 / 12) ** 0.25, "color": (0.9, 1, 0.9)}, None),
        ("illum 3\nKd 0 0 0\nKs 0.9 0.8 0.7", "mirror", {"color": (0.9, 0.8, 0.7)}, None),
        ("illum 3\nKd 0 0 0\nKs 1 1 1\nNs 30", "pbr", {"metallic": 1.0, "roughness": (2 / 32) ** 0.25}, None),
        ("illum 3\nKd 0.5 0.5 0.5\nKs 1 1 1", "pbr", {"metallic": 0.0, "color": (0.5, 0.5, 0.5)}, "Fresnel"),
        ("Kd 0.5 0.4 0.3\nPr 0.25\nPm 1", "pbr", {"roughness": 0.25, "metallic": 1.0}, None),
        ("Kd 0.5 0.4 0.3\nKs 0.5 0.5 0.5\nillum 1", "diffuse", {"color": (0.5, 0.4, 0.3)}, None),
        ("Kd 0.5 0.4 0.3\nKs 0 0 0\nNs 10", "diffuse", {"color": (0.5, 0.4, 0.3)}, None),
        ("Kd 0.5 0.4 0.3\nd 0.5", "diffuse", {}, "alpha transparency"),
        ("Kd 1.5 0.5 0.5", "diffuse", {"color": (1, 0.5, 0.5)}, "clamped"),
        ("Kd 0.5\nmap_Ks spec.png", "diffuse", {"color": (0.5, 0.5, 0.5)}, "map_ks ignored"),
        ("Kd 0.5\nmap_Kd -s 2 2 1 tex.png", "diffuse", {}, "-s 2 2 1 ignored"),
        ("Kd 0.5\nPc 0.3", "diffuse", {}, "pc 0.3 ignored"),
        ("Kd 0.5\nfoo 1 2", "diffuse", {}, "1 statement(s) torchpt does not know ignored (m.mtl line(s) 3)"),
    ])
    def test_mapping_table(self, tmp_path, body, kind, params, note):
        p = tmp_path / "m.mtl"
        p.write_text("newmtl m\n" + body + "\n")
        materials, errors = read_libraries([p])
        m = materials["m"]
        assert errors == [] and m.type == kind
        for k, v in params.items():
            assert m.params[k] == pytest.approx(v), k
        if note is None:
            assert m.notes == ()
        else:
            assert len(m.notes) >= 1 and any(note in n for n in m.notes), m.notes

    def test_roughness_from_ns(self):
        assert roughness_from_ns(0) == 1.0 and roughness_from_ns(-5) == 1.0
        assert roughness_from_ns(1000) == pytest.approx((2 / 1002) ** 0.25)
        # alpha = roughness^2 is the Beckmann width sqrt(2 / (Ns + 2)) (Walter et al. 2007)
        assert roughness_from_ns(48) ** 2 == pytest.approx(np.sqrt(2 / 50))

    def test_texture_options_and_bump(self, tmp_path):
        p = tmp_path / "m.mtl"
        p.write_text("newmtl m\nKd 1 1 1\nmap_Kd -clamp on -o 0 0 tex dir\\tex.png\n"
                     "map_bump -bm 0.5 -imfchan g h.png\n")
        m = read_libraries([p])[0]["m"]
        base, normal = m.textures["base_color"], m.textures["normal"]
        assert base.mode == "clamp" and base.path == tmp_path / "tex dir" / "tex.png"  # backslashes, spaces
        assert normal.height_scale == 0.5 and normal.channel == 1
        assert len(m.notes) == 1 and "converted to a normal map" in m.notes[0]

    def test_norm_wins_over_bump(self, tmp_path):
        p = tmp_path / "m.mtl"
        p.write_text("newmtl m\nKd 1 1 1\nbump h.png\nnorm n.png\n")
        m = read_libraries([p])[0]["m"]
        assert m.textures["normal"].height_scale is None and any("bump ignored" in n for n in m.notes)

    def test_bad_number_names_library_and_line(self, tmp_path):
        # Recorded, not raised: it matters only to a scene that uses the file's materials,
        # and the message names the statement and the line, never the value.
        obj = quad_obj(tmp_path, "newmtl red\nKd 1 x 0\n")
        m = quiet_load(obj)
        assert m.material_errors == (f"{tmp_path / 'quads.mtl'}:2: Kd: expected a number",)

    def test_missing_library_and_undefined_name_are_recorded_not_raised(self, tmp_path):
        m = quiet_load(quad_obj(tmp_path, None))
        assert m.material_errors == (f"material library not found: {tmp_path / 'quads.mtl'}",)
        assert m.material.eq(-1).all()
        m = quiet_load(quad_obj(tmp_path, "newmtl red\nKd 1 0 0\n", name="half"))
        assert len(m.material_warnings) == 1 and "'shiny' not defined" in m.material_warnings[0]
        centre = m.vertices[m.faces].mean(1)
        assert m.material[centre[:, 0] > 1].eq(-1).all()
        assert m.material[(centre[:, 0] < 1) & (centre[:, 1] < 1)].eq(0).all()

    def test_every_mtllib_is_read(self, tmp_path):
        (tmp_path / "a.mtl").write_text("newmtl red\nKd 1 0 0\n")
        (tmp_path / "b.mtl").write_text("newmtl shiny\nKd 0 1 0\n")
        obj = quad_obj(tmp_path, None)
        obj.write_text(obj.read_text().replace("mtllib quads.mtl", "mtllib a.mtl\nmtllib b.mtl"))
        m = quiet_load(obj)
        centre = m.vertices[m.faces].mean(1)
        assert m.material[centre[:, 0] > 1].eq(1).all() and [x.name for x in m.materials] == ["red", "shiny"]


# -- glTF / GLB --------------------------------------------------------------------------------
def expected_world() -> np.ndarray:
    """The quad's world transform in textured_gltf, composed independently of the reader."""
    # quaternion (0, 0, sin 45, cos 45): 90 degrees about z
    parent = np.array([[0, -1, 0, 10], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]) @ np.diag([2.0, 2, 2, 1])
    child = np.eye(4)
    child[2, 3] = 5
    return parent @ child


class TestGltf:
    @pytest.mark.parametrize("glb", [False, True])
    def test_nodes_attributes_and_materials(self, tmp_path, glb):
        m = quiet_load(textured_gltf(tmp_path, glb=glb))
        w = expected_world()
        quad = QUAD @ w[:3, :3].T + w[:3, 3]
        assert torch.allclose(m.vertices[:4], torch.from_numpy(quad), atol=1e-12)
        assert torch.allclose(m.vertices[1], torch.tensor([10.0, 2, 10], dtype=torch.float64), atol=1e-12)
        assert torch.allclose(m.vertices[4:], torch.tensor([[0, 0, 1], [1, 0, 1], [0, 1, 1.0]], dtype=torch.float64))
        assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [4, 5, 6]] and m.material.tolist() == [0, 0, 1]
        assert torch.allclose(m.normals[:4], torch.tensor([0, 0, 1.0], dtype=torch.float64))
        assert torch.isnan(m.normals[4:]).all()  # the glass triangle has none: flat shading
        assert torch.allclose(m.uvs[:4], torch.from_numpy(QUAD[:, :2]))  # v flipped back to OBJ's convention
        assert torch.allclose(m.tangents[:4], torch.tensor([0, 1, 0, 1.0], dtype=torch.float64), atol=1e-12)
        painted, glass = m.materials
        assert painted.type == "pbr" and painted.notes == ()
        assert_params(painted.params, {"color": (1.0, 0.5, 0.25), "metallic": 0.3, "roughness": 0.6,
                                       "emission": (4.0, 2.0, 0.0)})
        assert set(painted.textures) == {"base_color", "roughness_metallic", "normal"}  # no emissiveTexture
        base = painted.textures["base_color"]
        assert base.mode == "clamp" and painted.textures["roughness_metallic"].mode == "wrap"
        assert (base.path is None) == glb and (base.data is not None) == glb
        assert painted.textures["roughness_metallic"].data is not None
        assert glass.type == "dielectric" and assert_params(glass.params, {"ior": 1.33, "color": (0.9, 1, 0.9)}) is None
        assert glass.notes == ()
        assert m.default_material.params == {"color": (1.0, 1.0, 1.0), "metallic": 1.0, "roughness": 1.0}

    @pytest.mark.parametrize("glb", [False, True])
    def test_uv_convention_matches_texture_lookup(self, tmp_path, glb):
        """glTF v = 0 is the image's top row: after the flip, torchpt's lookup sees the same texel."""
        m = quiet_load(textured_gltf(tmp_path, glb=glb))
        ref = m.materials[0].textures["base_color"]
        image, _ = load_texture(ref.path if ref.path is not None else ref.data, srgb=False)
        texel = bilinear(image, m.uvs[:4], "clamp")
        red, blue = torch.tensor([1.0, 0, 0]), torch.tensor([0, 0, 1.0])
        # vertices 2, 3 sit at y = 1: glTF v = 0, the top (red) row; 0, 1 at the bottom (blue)
        assert torch.allclose(texel[[2, 3]], red.expand(2, 3)) and torch.allclose(texel[[0, 1]], blue.expand(2, 3))

    def test_glb_and_gltf_agree(self, tmp_path):
        (tmp_path / "a").mkdir()
        (tmp_path / "b").mkdir()
        a, b = quiet_load(textured_gltf(tmp_path / "a")), quiet_load(textured_gltf(tmp_path / "b", glb=True))
        for k in ("vertices", "faces", "uvs", "material"):
            assert torch.equal(getattr(a, k), getattr(b, k)), k
        ta, tb = a.materials[0].textures["base_color"], b.materials[0].textures["base_color"]
        assert torch.equal(load_texture(ta.path)[0], load_texture(tb.data)[0])

    def test_mirroring_node_keeps_the_front_face(self, tmp_path):
        w = GltfWriter()
        prim = {"attributes": {"POSITION": w.accessor(QUAD), "NORMAL": w.accessor(np.tile([0, 0, 1.0], (4, 1))),
                               "TEXCOORD_0": w.accessor(QUAD[:, :2]),
                               "TANGENT": w.accessor(np.tile([1, 0, 0, 1.0], (4, 1)))},
                "indices": w.accessor(np.array([0, 1, 2, 0, 2, 3]), 5123)}
        w.add("meshes", {"primitives": [prim]})
        w.add("nodes", {"mesh": 0, "scale": [-1, 1, 1]})
        w.doc["scenes"][0]["nodes"] = [0]
        m = quiet_load(w.save(tmp_path / "mirror.gltf"))
        c = m.vertices[m.faces]
        face_n = torch.linalg.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        assert (face_n[:, 2] > 0).all()  # the winding was reversed with the mirror
        assert torch.allclose(m.normals, torch.tensor([0, 0, 1.0], dtype=torch.float64))
        assert torch.allclose(m.tangents, torch.tensor([-1, 0, 0, -1.0], dtype=torch.float64))
        assert m.material.eq(-1).all() and m.materials == ()

    def test_strip_fan_sparse_and_normalized(self, tmp_path):
        w = GltfWriter()
        pos = w.accessor(QUAD)
        uv8 = w.accessor(np.array([[0, 0], [255, 0], [255, 255], [0, 255]]), 5121, normalized=True)
        w.add("meshes", {"primitives": [{"attributes": {"POSITION": pos, "TEXCOORD_0": uv8}, "mode": 5,
                                         "indices": w.accessor(np.array([0, 1, 3, 2]), 5123)},
                                        {"attributes": {"POSITION": pos}, "mode": 6}]})
        # sparse: vertices 1 and 2 of an all-zero accessor become (1, 0, 0) and (0, 1, 0)
        zero = {"componentType": 5126, "count": 3, "type": "VEC3",
                "sparse": {"count": 2, "indices": {"bufferView": w.view(np.array([1, 2], "<u2").tobytes()),
                                                   "componentType": 5123},
                           "values": {"bufferView": w.view(np.array([1, 0, 0, 0, 1, 0], "<f4").tobytes())}}}
        w.add("accessors", zero)
        w.doc["meshes"][0]["primitives"].append({"attributes": {"POSITION": len(w.doc["accessors"]) - 1}})
        w.add("nodes", {"mesh": 0})
        w.doc["scenes"][0]["nodes"] = [0]
        m = quiet_load(w.save(tmp_path / "prims.gltf"))
        c = m.vertices[m.faces]
        assert m.num_triangles == 5
        face_n = torch.linalg.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        assert (face_n[:, 2] > 0).all()  # strips alternate their order, fans keep it: all counter-clockwise
        assert torch.allclose(m.uvs[:4], torch.tensor([[0, 1], [1, 1], [1, 0], [0, 0.0]], dtype=torch.float64))
        assert torch.equal(c[4], torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]], dtype=torch.float64))

    def test_against_trimesh_export(self, tmp_path):
        """trimesh's exporter and loader are the reference for positions under a scene graph."""
        trimesh = pytest.importorskip("trimesh")
        scene = trimesh.Scene()
        box = trimesh.creation.box()
        scene.add_geometry(box, node_name="box", transform=trimesh.transformations.compose_matrix(
            scale=[2, 1, 1], angles=[0.3, 0.2, 0.1], translate=[1, 2, 3]))
        scene.add_geometry(trimesh.creation.icosphere(1), node_name="ball",
                           transform=trimesh.transformations.translation_matrix([5, 0, 0]))
        p = tmp_path / "scene.glb"
        scene.export(str(p))
        ours = quiet_load(p)
        ref = trimesh.load(str(p), process=False)
        theirs = np.concatenate([trimesh.transform_points(ref.geometry[g].vertices, t)
                                 for t, g in (ref.graph[n] for n in ref.graph.nodes_geometry)])
        a, b = ours.vertices.numpy(), theirs
        assert a.shape == b.shape
        order = lambda x: x[np.lexsort(np.round(x, 9).T)]  # noqa: E731
        assert np.allclose(order(a), order(b), atol=1e-9)

    def test_node_matrix(self):
        m = node_matrix({"translation": [1, 2, 3], "rotation": [0, 0, 1, 0], "scale": [1, 2, 1]})
        # rotation by 180 degrees about z after the scale, then the translation
        assert np.allclose(m @ [1, 1, 0, 1], [1 - 1, 2 - 2, 3, 1])

    def test_material_extensions_and_notes(self, tmp_path):
        w = GltfWriter()
        w.add("meshes", {"primitives": [{"attributes": {"POSITION": w.accessor(QUAD[:3])}, "material": i}
                                        for i in range(4)]})
        w.add("nodes", {"mesh": 0})
        w.doc["scenes"][0]["nodes"] = [0]
        w.add("materials", {"name": "unlit", "pbrMetallicRoughness": {"baseColorFactor": [0.2, 0.4, 0.6, 1]},
                            "extensions": {"KHR_materials_unlit": {}}})
        w.add("materials", {"name": "frosted", "pbrMetallicRoughness": {"roughnessFactor": 0.4, "metallicFactor": 0},
                            "extensions": {"KHR_materials_transmission": {"transmissionFactor": 0.5}}})
        w.add("materials", {"name": "blend", "alphaMode": "BLEND",
                            "extensions": {"KHR_materials_clearcoat": {"clearcoatFactor": 1},
                                           "KHR_materials_ior": {"ior": 2.0}}})
        w.add("materials", {"name": "sg", "extensions": {"KHR_materials_pbrSpecularGlossiness": {
            "diffuseFactor": [0.5, 0.5, 0.5, 1], "glossinessFactor": 0.8}}})
        m = quiet_load(w.save(tmp_path / "ext.gltf"))
        unlit, frosted, blend, sg = m.materials
        assert unlit.type == "emitter" and unlit.params == {"emission": (0.2, 0.4, 0.6)} and len(unlit.notes) == 1
        assert frosted.type == "rough_dielectric" and frosted.params["roughness"] == 0.4
        assert frosted.params["ior"] == 1.5 and any("fully transmissive" in n for n in frosted.notes)
        assert blend.type == "pbr" and len(blend.notes) == 3
        assert any("alphaMode BLEND" in n for n in blend.notes) and any("clearcoat" in n for n in blend.notes)
        assert any("ior 2" in n for n in blend.notes)
        assert sg.type == "pbr" and sg.params["roughness"] == pytest.approx(0.2) and sg.params["metallic"] == 0


# -- PLY / STL ---------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".ply", ".stl"])
def test_ply_stl_have_no_materials(tmp_path, suffix):
    trimesh = pytest.importorskip("trimesh")
    p = tmp_path / f"box{suffix}"
    trimesh.creation.box().export(str(p))
    m = quiet_load(p)
    assert m.num_triangles == 12 and m.material is None and m.materials == () and m.default_material is None
    assert torch.allclose(m.vertices.abs(), torch.tensor(0.5, dtype=torch.float64))


# -- malformed files ---------------------------------------------------------------------------
def _truncated(tmp_path: Path, name: str) -> Path:
    trimesh = pytest.importorskip("trimesh")
    p = tmp_path / name
    if name.endswith(".obj"):  # cut inside the last face
        p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4")
        return p
    if name.endswith(".glb"):
        data = textured_gltf(tmp_path, glb=True, name="whole").read_bytes()
    else:
        kw = {"encoding": "ascii"} if "ascii" in name else {}
        trimesh.creation.box().export(str(p), **kw)
        data = p.read_bytes()
    p.write_bytes(data[:-40])
    return p


@pytest.mark.parametrize("name, snippet", [
    ("cut.obj", "a face needs at least 3 corners"),
    ("cut.ply", "cannot read mesh"),
    ("cut_ascii.ply", "truncated file"),
    ("cut.glb", "truncated GLB"),
])
def test_truncated_files(tmp_path, name, snippet):
    p = _truncated(tmp_path, name)
    with pytest.raises(SceneError, match=snippet) as info:
        load_mesh(p)
    assert str(info.value).startswith(str(p))


def test_short_vertex_names_line(tmp_path):
    p = tmp_path / "v.obj"
    p.write_text("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(SceneError, match="a vertex needs 3 coordinates") as info:
        load_mesh(p)
    assert info.value.line == 2 and str(info.value).startswith(f"{p}:2:")


@pytest.mark.parametrize("edit, snippet", [
    (lambda d: "{ not json", ":1: invalid glTF JSON: .* \\(column 3\\)"),
    (lambda d: json.dumps({**d, "asset": {"version": "1.0"}}), "glTF version 1.0 is not supported"),
    (lambda d: json.dumps({**d, "extensionsRequired": ["KHR_draco_mesh_compression"]}), "KHR_draco_mesh_compression"),
    (lambda d: json.dumps({**d, "buffers": [{"uri": "gone.bin", "byteLength": 8}]}),
     "buffer 0: file not found: .*gone.bin"),
    (lambda d: json.dumps({**d, "buffers": [{**d["buffers"][0], "byteLength": 10 ** 6}]}), "buffer 0 is truncated"),
    (lambda d: json.dumps({k: v for k, v in d.items() if k != "accessors"}), "malformed glTF: missing key 'accessors'"),
])
def test_malformed_gltf(tmp_path, edit, snippet):
    p = textured_gltf(tmp_path)
    p.write_text(edit(json.loads(p.read_text())))
    with pytest.raises(SceneError, match=snippet) as info:
        load_mesh(p)
    assert str(info.value).startswith(str(p))


def test_accessor_past_its_view(tmp_path):
    p = textured_gltf(tmp_path)
    d = json.loads(p.read_text())
    d["accessors"][0]["count"] = 400
    p.write_text(json.dumps(d))
    with pytest.raises(SceneError, match="accessor 0 \\(POSITION\\) reads past the end"):
        load_mesh(p)


# -- degenerate triangles ----------------------------------------------------------------------
DEGENERATE_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nv nan 0 0\nf 1 2 3\nf 1 2 4\nf 1 5 3\n"


def test_degenerate_triangles_dropped_with_one_warning(tmp_path):
    p = tmp_path / "bad.obj"
    p.write_text(DEGENERATE_OBJ)
    m, messages = recorded(load_mesh, p)
    assert m.num_triangles == 1 and m.dropped == 2 and m.faces.tolist() == [[0, 1, 2]]
    assert messages == [f"{p}: dropped 2 degenerate triangle(s) (zero area or non-finite vertices)"]


def test_all_degenerate_is_an_error(tmp_path):
    p = tmp_path / "flat.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv nan 1 0\nf 1 2 3\nf 1 2 4\n")
    with pytest.raises(SceneError, match="all 2 triangles are degenerate"):
        load_mesh(p)


# -- height maps -------------------------------------------------------------------------------
def test_height_to_normal():
    flat = height_to_normal(torch.full((3, 4), 0.7), 5.0)
    assert torch.equal(flat, torch.tensor([0.5, 0.5, 1.0]).expand(3, 4, 3))
    ramp_u = torch.arange(4.0).expand(3, 4) / 3  # rises to the right (+u)
    n = 2 * height_to_normal(ramp_u, 2.0, "clamp") - 1
    expect = torch.nn.functional.normalize(torch.tensor([-2 / 3, 0, 1.0]), dim=0)
    assert torch.allclose(n[1, 1], expect, atol=1e-6) and torch.allclose(n[1, 2], expect, atol=1e-6)
    ramp_v = torch.arange(3.0).flip(0)[:, None].expand(3, 4)  # row 0 (the top, +v) is highest
    n = 2 * height_to_normal(ramp_v, 1.0) - 1
    assert n[1, 0, 1] < 0 and n[1, 0, 0] == 0  # tilted away from +v


def test_import_without_pillow(tmp_path):
    """trimesh needs Pillow for OBJ and glTF textures; torchpt's import does not."""
    write_png(tmp_path / "tex.png", [[[1, 1, 1]]])
    obj = quad_obj(tmp_path, "newmtl red\nKd 1 0 0\nmap_Kd tex.png\nnewmtl shiny\nKd 0 1 0\n")
    glb = textured_gltf(tmp_path, glb=True)
    code = ("import sys; sys.modules['PIL'] = None\n"  # any `import PIL` now fails
            "from torchpt.io.mesh import load_mesh\n"
            f"a, b = load_mesh({str(obj)!r}), load_mesh({str(glb)!r})\n"
            "print(sorted(set(a.material.tolist())), a.uvs is not None, b.material.tolist(), b.uvs is not None,\n"
            "      sorted(b.materials[0].textures))\n")
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(root)})
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[0] == "[-1, 0, 1] True [0, 0, 1] True ['base_color', 'normal', 'roughness_metallic']"
