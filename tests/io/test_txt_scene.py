"""The .txt loader against docs/scene-format-txt.md."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import pytest
import torch

from torchpt.errors import SceneError
from torchpt.geometry.transforms import trs
from torchpt.io.txt_scene import load_txt_scene
from torchpt.materials.registry import MATERIAL_TYPES

DATA = Path(__file__).resolve().parents[1] / "data"

KIND = {name: mt.kind for name, mt in MATERIAL_TYPES.items()}
TINY = (DATA / "tiny.txt").read_text()


def write(tmp_path: Path, text: str, name: str = "scene.txt") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def material_block(i: int, rgb="1 1 1", spec="1 1 1", refl=0, refr=0, ior=0, emit=0, extra="") -> str:
    return (f"MATERIAL {i}\nRGB {rgb}\nSPECEX 0\nSPECRGB {spec}\nREFL {refl}\nREFR {refr}\n"
            f"REFRIOR {ior}\nEMITTANCE {emit}\n{extra}\n")


CAMERA = "CAMERA\nRES 32 16\nFOVY 45\nITERATIONS 2\nDEPTH 4\nFILE t\nEYE 0 0 5\nLOOKAT 0 0 0\nUP 0 1 0\n\n"
SPHERE = "OBJECT 0\nsphere\nmaterial 0\nTRANS 0 0 0\nROTAT 0 0 0\nSCALE 1 1 1\n"


# -- the shared example scenes ----------------------------------------------------------------
class TestSharedScenes:
    def test_cornell(self, shared):
        s = load_txt_scene(shared / "scenes" / "cornell.txt")
        assert s.name == "cornell" and s.spp == 5000 and s.max_depth == 8
        assert len(s.objects) == 6 and len(s.triangles) == 6 * 12  # six cubes
        assert len(s.spheres) == 1
        assert s.materials.kind.tolist() == [KIND["emitter"]] + [KIND["diffuse"]] * 3 + [KIND["mirror"]]
        assert torch.allclose(s.materials.emission[0], torch.tensor([5.0, 5.0, 5.0]))
        assert torch.allclose(s.materials.specular_color[4], torch.tensor([0.98] * 3))
        cam = s.camera
        assert cam.fov_y == 90.0 and (cam.width, cam.height) == (800, 800)
        assert cam.eye == (0.0, 5.0, 10.5) and cam.lookat == (0.0, 5.0, 0.0) and cam.up == (0.0, 1.0, 0.0)
        assert s.info["textures"] == {} and s.info["background"] is None
        # the mirror sphere: centre (-1, 4, -1), radius 0.5 * 3
        assert torch.allclose(s.spheres.to_world[0], torch.tensor([[3.0, 0, 0, -1], [0, 3, 0, 4], [0, 0, 3, -1]]))

    def test_cornell_spheres(self, shared):
        s = load_txt_scene(shared / "scenes" / "cornell_spheres.txt")
        assert len(s.triangles) == 7 * 12 and len(s.spheres) == 2
        assert s.materials.kind.tolist()[-1] == KIND["dielectric"]
        assert s.materials.ior[-1].item() == pytest.approx(1.5)
        assert s.spheres.material.tolist() == [4, 5]

    def test_cornell_bunny(self, shared):
        s = load_txt_scene(shared / "scenes" / "cornell_bunny.txt")
        assert len(s.triangles) == 6 * 12 + 3674 and s.spheres is None
        assert s.objects.count.tolist()[-1] == 3674
        assert s.triangles.normals is None  # bunny.obj has no vn lines
        bunny = s.triangles.vertices[72:].reshape(-1, 3)
        assert bunny[:, 1].min().item() == pytest.approx(0.0, abs=0.05)  # sits on the floor (y = 0)

    def test_cornell_dragon(self, shared):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the scan has a few zero-area triangles, dropped with a warning
            s = load_txt_scene(shared / "scenes" / "cornell_dragon.txt")
        assert len(s.triangles) + s.info["dropped_triangles"] == 6 * 12 + 871_414
        assert s.name == "cornell_dragon"


# -- semantics --------------------------------------------------------------------------------
def test_transform_order_is_T_Rx_Ry_Rz_S(tmp_path):
    """Closed form: corner (0.5, 0.5, 0.5) under S=(2,3,4), Rz 90, Ry 90, Rx 90, T=(1,2,3)."""
    text = material_block(0) + CAMERA + ("OBJECT 0\ncube\nmaterial 0\nTRANS 1 2 3\nROTAT 90 90 90\n"
                                         "SCALE 2 3 4\n")
    s = load_txt_scene(write(tmp_path, text))
    corners = s.triangles.vertices.reshape(-1, 3).double()
    # S: (1, 1.5, 2); Rz90 (x,y,z)->(-y,x,z): (-1.5, 1, 2); Ry90 (x,y,z)->(z,y,-x): (2, 1, 1.5);
    # Rx90 (x,y,z)->(x,-z,y): (2, -1.5, 1); T: (3, 0.5, 4)
    expect = torch.tensor([3.0, 0.5, 4.0], dtype=torch.float64)
    assert (corners - expect).norm(dim=1).min().item() < 1e-5
    # and every corner agrees with trs() (the object-to-world matrix of the format)
    m = trs((1, 2, 3), (90, 90, 90), (2, 3, 4))
    all_c = torch.tensor([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)], dtype=torch.float64)
    world = all_c @ m[:3, :3].T + m[:3, 3]
    for c in corners:
        assert (world - c).norm(dim=1).min().item() < 1e-5
    # a different order (S then Rx, Ry, Rz) would put that corner elsewhere
    assert (corners - torch.tensor([3.0, 4.5, 2.0], dtype=torch.float64)).norm(dim=1).min().item() > 0.1


@pytest.mark.parametrize("fovy", [10.0, 22.5, 45.0, 89.0])
def test_fovy_is_doubled(tmp_path, fovy):
    s = load_txt_scene(write(tmp_path, material_block(0) + CAMERA.replace("FOVY 45", f"FOVY {fovy}") + SPHERE))
    assert s.camera.fov_y == pytest.approx(2 * fovy)
    # the quirk: the image plane spans +-tan(FOVY) at unit distance, i.e. tan(fov_y / 2)
    assert math.tan(math.radians(s.camera.fov_y / 2)) == pytest.approx(math.tan(math.radians(fovy)))


def test_camera_fields(tmp_path):
    cam = CAMERA.replace("UP 0 1 0\n", "UP 0 1 0\nAPERTURE 0.25\nFOCALDIST 4\n")
    s = load_txt_scene(write(tmp_path, material_block(0) + cam + SPHERE))
    c = s.camera
    assert (c.width, c.height) == (32, 16) and c.aperture == 0.25 and c.focal_distance == 4.0
    assert s.spp == 2 and s.max_depth == 4 and s.name == "t"


@pytest.mark.parametrize("refl, refr, kind", [(0, 0, "diffuse"), (1, 0, "mirror"), (0, 1, "dielectric"),
                                              (0.3, 0, "mixture"), (0, 0.4, "mixture"), (0.25, 0.5, "mixture")])
def test_material_mapping(tmp_path, refl, refr, kind):
    text = material_block(0, rgb=".1 .2 .3", spec=".4 .5 .6", refl=refl, refr=refr, ior=1.33) + CAMERA + SPHERE
    m = load_txt_scene(write(tmp_path, text)).materials
    assert m.kind.tolist() == [KIND[kind]]
    if kind in ("mirror", "dielectric", "mixture"):
        assert torch.allclose(m.specular_color[0], torch.tensor([.4, .5, .6]))
    if kind in ("diffuse", "mixture"):
        assert torch.allclose(m.base_color[0], torch.tensor([.1, .2, .3]))
    if kind == "mixture":
        assert m.p_reflect[0].item() == pytest.approx(refl) and m.p_refract[0].item() == pytest.approx(refr)
    if kind == "dielectric" or (kind == "mixture" and refr > 0):
        assert m.ior[0].item() == pytest.approx(1.33)


def test_emitter_mapping_allows_bright_rgb(tmp_path):
    text = material_block(0, rgb="2 1 0.5", refl=1, emit=3) + CAMERA + SPHERE  # EMITTANCE wins over REFL
    m = load_txt_scene(write(tmp_path, text)).materials
    assert m.kind.tolist() == [KIND["emitter"]]
    assert torch.allclose(m.emission[0], torch.tensor([6.0, 3.0, 1.5]))


def test_refrior_zero_is_fine_without_refraction(tmp_path):
    text = material_block(0, refl=0.5, refr=0, ior=0) + CAMERA + SPHERE
    m = load_txt_scene(write(tmp_path, text)).materials
    assert m.kind.tolist() == [KIND["mixture"]] and m.ior[0].item() > 0


def test_any_whitespace_tabs_crlf_and_comments(tmp_path):
    messy = "\r\n".join("\t " + "  \t".join(line.split()) + " \t" if line and not line.startswith("//") else line
                        for line in TINY.splitlines())
    messy = "// leading comment\r\n" + messy.replace("MATERIAL 1", "// a comment inside\r\nMATERIAL 1")
    a = load_txt_scene(DATA / "tiny.txt")
    b = load_txt_scene(write(tmp_path, messy))
    assert torch.equal(a.triangles.vertices, b.triangles.vertices)
    assert torch.equal(a.spheres.to_world, b.spheres.to_world)
    assert torch.equal(a.materials.base_color, b.materials.base_color)
    assert a.camera == b.camera


def test_forward_material_reference(tmp_path):
    text = CAMERA + SPHERE + "\n" + material_block(0)
    assert len(load_txt_scene(write(tmp_path, text)).spheres) == 1


TRI_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nvn 0 0 1\nvn 0 0 1\nf 1//1 2//2 3//3\n"


def test_scenes_fallback_to_bare_name(tmp_path):
    """`../scenes/<file>` that does not exist is retried as the bare name next to the scene."""
    d = tmp_path / "elsewhere"
    d.mkdir()
    (d / "tri.obj").write_text(TRI_OBJ)
    text = material_block(0) + CAMERA + "OBJECT 0\nmesh ../scenes/tri.obj\nmaterial 0\nTRANS 0 0 0\n" \
                                        "ROTAT 0 0 0\nSCALE 1 1 1\n"
    s = load_txt_scene(write(d, text))
    assert len(s.triangles) == 1
    assert s.triangles.normals is not None  # the file's own vn
    assert torch.allclose(s.triangles.normals[0], torch.tensor([[0.0, 0, 1]] * 3))


def test_relative_paths_from_scene_folder(tmp_path):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "tri.obj").write_text(TRI_OBJ)
    sub = tmp_path / "scenes"
    sub.mkdir()
    text = material_block(0) + CAMERA + "OBJECT 0\nmesh ../meshes/tri.obj\nmaterial 0\nTRANS 0 0 0\n" \
                                        "ROTAT 0 0 0\nSCALE 2 2 2\n"
    s = load_txt_scene(write(sub, text))
    assert s.triangles.vertices.abs().max().item() == pytest.approx(2.0)


def _png(path, value=0.5, size=(4, 4)):
    import numpy as np

    from torchpt.io.images import write_image
    write_image(path, np.full((*size, 3), value, dtype=np.float32))


def test_textures_and_background_loaded(tmp_path):
    import warnings as w

    from torchpt.environment import Environment
    for f in ("wood.png", "bump.png", "sky.png"):
        _png(tmp_path / f)
    text = (material_block(0, extra="COLORMAP wood.png\nNORMALMAP bump.png") + material_block(1, extra="EMITMAP wood.png")
            + CAMERA + SPHERE + "\nBACK 0\nIMG ../scenes/sky.png\n")
    with w.catch_warnings():
        w.simplefilter("error")
        s = load_txt_scene(write(tmp_path, text))
    assert s.info["textures"] == {0: {"base_color": tmp_path / "wood.png", "normal": tmp_path / "bump.png"},
                                  1: {"emission": tmp_path / "wood.png"}}
    assert s.info["background"] == {"image": tmp_path / "sky.png"}
    assert isinstance(s.background, Environment) and s.background.image.shape == (4, 4, 3)
    m = s.materials
    # wood.png twice: one colour texture (sRGB-decoded), one data map (normal, linear)
    assert len(s.textures) == 2 and m.tex_base_color[0] == m.tex_emission[1] != m.tex_normal[0]
    assert m.tex_base_color[1] == -1 and m.tex_roughness_metallic.eq(-1).all()
    srgb_half = ((0.5 * 255 / 255 + 0.055) / 1.055) ** 2.4
    assert s.textures.images[int(m.tex_base_color[0])][0, 0, 0].item() == pytest.approx(srgb_half, abs=3e-3)
    assert s.textures.images[int(m.tex_normal[0])][0, 0, 0].item() == pytest.approx(128 / 255, abs=1e-6)
    assert m.emission[1].tolist() == [1.0, 1.0, 1.0]  # EMITMAP without EMITTANCE: texture x 1


def test_roughmap_makes_diffuse_pbr_and_bad_texture_names_line(tmp_path):
    from torchpt.materials.registry import KIND_NAMES
    _png(tmp_path / "rm.png")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG")
    s = load_txt_scene(write(tmp_path, material_block(0, extra="ROUGHMAP rm.png") + CAMERA + SPHERE))
    assert KIND_NAMES[int(s.materials.kind[0])] == "pbr" and s.materials.tex_roughness_metallic[0] == 0
    with pytest.raises(SceneError, match="cannot use texture 'broken.png'") as e:
        load_txt_scene(write(tmp_path, material_block(0, extra="COLORMAP broken.png") + CAMERA + SPHERE))
    assert e.value.line is not None


def test_colormap_on_a_light_textures_its_emission(tmp_path):
    """COLORMAP multiplies RGB, and a light emits RGB x EMITTANCE: so the map tints the emission."""
    import numpy as np

    import torchpt
    from torchpt.config import RenderSettings
    from torchpt.io.images import write_image
    write_image(tmp_path / "red.png", np.tile(np.array([1.0, 0.0, 0.0], np.float32), (4, 4, 1)))
    light = material_block(0, rgb="1 1 1", emit=2, extra="COLORMAP red.png")
    s = load_txt_scene(write(tmp_path, light + CAMERA + SPHERE.replace("SCALE 1 1 1", "SCALE 6 6 6")))
    m = s.materials
    assert s.info["textures"] == {0: {"emission": tmp_path / "red.png"}}
    assert int(m.tex_emission[0]) >= 0 and int(m.tex_base_color[0]) == -1
    assert m.emission[0].tolist() == [2.0, 2.0, 2.0]  # RGB x EMITTANCE, times the map at render time
    img = torchpt.render(s, spp=1, settings=RenderSettings(max_depth=1, seed=0)).color
    centre = img[8, 16]
    assert centre[0].item() > 1.0 and centre[1].item() == 0.0 and centre[2].item() == 0.0


def test_colormap_on_a_light_is_read_and_checked(tmp_path):
    (tmp_path / "broken.png").write_bytes(b"\x89PNG")
    text = material_block(0, emit=5, extra="COLORMAP broken.png") + CAMERA + SPHERE
    with pytest.raises(SceneError, match="MATERIAL 0: cannot use texture 'broken.png'") as e:
        load_txt_scene(write(tmp_path, text))
    assert e.value.line == 9  # the COLORMAP line
    _png(tmp_path / "a.png")
    text = material_block(0, emit=5, extra="COLORMAP a.png\nEMITMAP a.png") + CAMERA + SPHERE
    with pytest.raises(SceneError, match="COLORMAP and EMITMAP both set the light's emitted colour") as e:
        load_txt_scene(write(tmp_path, text))
    assert e.value.line == 10


def test_normal_and_rough_maps_on_a_light_warn(tmp_path):
    _png(tmp_path / "a.png")
    text = material_block(0, emit=5, extra="NORMALMAP a.png\nROUGHMAP a.png") + CAMERA + SPHERE
    path = write(tmp_path, text)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s = load_txt_scene(path)
    assert [str(x.message).split(" is ignored")[0] for x in w] == [f"{path}:9: NORMALMAP", f"{path}:10: ROUGHMAP"]
    assert s.info["textures"] == {}


# -- malformed files --------------------------------------------------------------------------
# (file in tests/data/bad, line or None, snippet of the problem)
BAD_TXT = [
    ("unknown_keyword.txt", 15, "unknown keyword 'REFLX'"),
    ("refl_count.txt", 15, "REFL expects 1 value, got 2"),
    ("non_numeric.txt", 12, "'abc' is not a number"),
    ("not_finite.txt", 18, "not a finite number"),
    ("negative_rgb.txt", 12, "RGB values must be >= 0"),
    ("rgb_above_one.txt", 12, "reflectance"),
    ("refl_refr_sum.txt", 16, "REFL + REFR must not exceed 1"),
    ("probability_range.txt", 16, "REFR is a probability"),
    ("refrior_zero.txt", 17, "REFRIOR must be > 0"),
    ("missing_keyword.txt", 11, "lacks SPECEX"),
    ("outside_block.txt", 16, "REFL outside a block"),
    ("missing_texture.txt", 19, "not found"),
    ("res_zero.txt", 21, "RES values must be > 0"),
    ("res_float.txt", 21, "not an integer"),
    ("fovy_90.txt", 22, "FOVY must lie in (0, 90)"),
    ("iterations_zero.txt", 23, "ITERATIONS must lie in [1, 2**32], got 0"),
    ("iterations_above_2_32.txt", 23, "ITERATIONS must lie in [1, 2**32], got 4294967297"),
    ("depth_zero.txt", 24, "DEPTH must be >= 1"),
    ("up_parallel.txt", 28, "parallel"),
    ("material_out_of_order.txt", 11, "out of order"),
    ("object_out_of_order.txt", 37, "out of order"),
    ("duplicate_camera.txt", 44, "duplicate CAMERA"),
    ("missing_camera.txt", None, "no CAMERA"),
    ("undefined_material.txt", 39, "material 9 is not defined"),
    ("missing_mesh.txt", 38, "mesh file not found"),
    ("unreadable_mesh.txt", 38, "cannot use mesh 'broken.ply'"),
    ("cube_with_values.txt", 31, "cube expects no values"),
    ("missing_scale.txt", 37, "lacks SCALE"),
    ("empty.txt", 1, "empty"),
]


@pytest.mark.parametrize("name, line, snippet", BAD_TXT, ids=[b[0] for b in BAD_TXT])
def test_bad_txt(name, line, snippet):
    path = DATA / "bad" / name
    with pytest.raises(SceneError) as info:
        load_txt_scene(path)
    err = info.value
    msg = str(err)
    assert name in msg and snippet in msg
    assert err.line == line
    prefix = f"{path}:{line}: " if line is not None else f"{path}: "
    assert msg.startswith(prefix)


def test_every_bad_file_is_in_the_table():
    listed = {b[0] for b in BAD_TXT}
    assert {p.name for p in (DATA / "bad").glob("*.txt")} == listed


@pytest.mark.parametrize("shape, snippet", [
    ("cylinder", "unknown shape 'cylinder' in OBJECT 0 (known shapes: cube, sphere, mesh <path>)"),
    ("Sphere", "unknown shape 'Sphere' in OBJECT 0 (did you mean 'sphere'?) (known shapes"),
    ("cylinder 1 2", "unknown shape 'cylinder'"),
])
def test_unknown_shape_names_its_line(tmp_path, shape, snippet):
    path = write(tmp_path, material_block(0) + CAMERA + SPHERE.replace("sphere", shape))
    with pytest.raises(SceneError) as e:
        load_txt_scene(path)
    assert str(e.value) == f"{path}:21: " + e.value.problem and snippet in e.value.problem


def test_object_without_shape_line(tmp_path):
    path = write(tmp_path, material_block(0) + CAMERA + SPHERE.replace("sphere\n", ""))
    with pytest.raises(SceneError, match="OBJECT 0 lacks its shape line") as e:
        load_txt_scene(path)
    assert e.value.line == 20
    path = write(tmp_path, material_block(0) + CAMERA + SPHERE.replace("sphere\nmaterial", "materal"))
    with pytest.raises(SceneError, match="unknown keyword 'materal' in OBJECT 0 \\(did you mean 'material'") as e:
        load_txt_scene(path)
    assert e.value.line == 21


CUBE = "OBJECT 0\ncube\nmaterial 0\nTRANS 0 0 0\nROTAT 0 0 0\nSCALE 1 1 1\n"
BAD_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 0 0\nf 1 2 4\nf 1 4 3\nf 1 2 5\n"  # one zero-area face


@pytest.mark.parametrize("shape, scale", [("cube", "0 0 0"), ("cube", "1 0 1"), ("cube", "1e-20 1e-20 1"),
                                          ("mesh bad.obj", "0 0 0"), ("mesh bad.obj", "2 2 0"),
                                          ("sphere", "1 0 1")])
def test_singular_transform_is_an_error_on_the_scale_line(tmp_path, shape, scale):
    (tmp_path / "bad.obj").write_text(BAD_OBJ)
    text = material_block(0, emit=5) + CAMERA + CUBE.replace("cube", shape).replace("SCALE 1 1 1", f"SCALE {scale}")
    path = write(tmp_path, text)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        with pytest.raises(SceneError, match=f"OBJECT 0: {shape.split()[0]} transform is singular") as e:
            load_txt_scene(path)
    assert e.value.line == 25 and str(e.value).startswith(f"{path}:25: ")
    if shape == "cube":
        assert not w  # the error alone, no degenerate-triangle warning beside it


def test_degenerate_triangle_warnings_name_scene_file_and_object(tmp_path):
    (tmp_path / "bad.obj").write_text(BAD_OBJ)
    needle = CUBE.replace("SCALE 1 1 1", "SCALE 1e-8 1e-8 1")
    meshes = "\n" + CUBE.replace("OBJECT 0\ncube", "OBJECT 1\nmesh bad.obj") \
        + "\n" + CUBE.replace("OBJECT 0\ncube", "OBJECT 2\nmesh bad.obj").replace("TRANS 0 0 0", "TRANS 0 0 -1")
    path = write(tmp_path, material_block(0, emit=5) + CAMERA + needle + meshes)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s = load_txt_scene(path)
    messages = [str(x.message) for x in w if "degenerate" in str(x.message)]
    assert messages == [f"{path}:20: OBJECT 0 (cube): dropped 4 degenerate triangle(s) (zero area or non-finite)",
                        f"{path}:28: OBJECT 1: {tmp_path / 'bad.obj'}: dropped 1 degenerate triangle(s) "
                        "(zero area or non-finite vertices)"]
    assert s.info["dropped_triangles"] == 4 + 2


def test_missing_scene_file(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        load_txt_scene(tmp_path / "nope.txt")


# -- property: the separators between tokens do not matter -----------------------------------
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_SEP = st.text(alphabet=" \t", min_size=1, max_size=4)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_whitespace_property(tmp_path, data):
    out = []
    for line in TINY.splitlines():
        if not line or line.startswith("//"):
            out.append(line)
            continue
        toks = line.split()
        lead = data.draw(st.text(alphabet=" \t", max_size=2))
        out.append(lead + toks[0] + "".join(data.draw(_SEP) + t for t in toks[1:]) + data.draw(_SEP))
    b = load_txt_scene(write(tmp_path, "\n".join(out)))
    a = load_txt_scene(DATA / "tiny.txt")
    assert torch.equal(a.triangles.vertices, b.triangles.vertices) and a.camera == b.camera
    assert torch.equal(a.materials.base_color, b.materials.base_color)



def test_emission_beyond_float32_names_the_material_line(tmp_path):
    # RGB x EMITTANCE, each finite, overflows the float32 material table.
    text = TINY.replace("RGB 1 1 1", "RGB 1e38 1 1").replace("EMITTANCE 5", "EMITTANCE 10", 1)
    with pytest.raises(SceneError, match=r"scene.txt:2: MATERIAL 0: emission: colour values must fit in float32"):
        load_txt_scene(write(tmp_path, text))


def test_a_translation_beyond_float32_names_the_object(tmp_path):
    with pytest.raises(SceneError, match=r"scene.txt:\d+: OBJECT 1: add_sphere: to_world has entries beyond "
                                         r"float32's range"):
        load_txt_scene(write(tmp_path, TINY.replace("TRANS 0 0 0", "TRANS 1e39 0 0")))

def test_underscore_numbers_rejected(tmp_path):
    with pytest.raises(SceneError, match="'1_0' is not an integer"):
        load_txt_scene(write(tmp_path, TINY.replace("ITERATIONS 4", "ITERATIONS 1_0")))


def test_a_non_finite_background_image_names_the_back_line(tmp_path):
    import numpy as np

    from torchpt.io.images import write_image

    sky = np.full((4, 4, 3), 0.5, dtype=np.float32)
    sky[1, 1, 0] = np.nan
    write_image(tmp_path / "sky.exr", sky, finite=False)
    text = material_block(0) + material_block(1) + CAMERA + SPHERE + "\nBACK 0\nIMG sky.exr\n"
    path = write(tmp_path, text)
    with pytest.raises(SceneError, match=r"scene\.txt:\d+: BACK 0: cannot use image 'sky.exr': .*non-finite"):
        load_txt_scene(path)
