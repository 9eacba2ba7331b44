"""Regression tests for hostile or careless input, one per kind of failure once found:
each must end in one TorchptError naming the file (and line where there is one), fast,
without quoting a file the scene merely names, and never with a non-finite output."""

from __future__ import annotations

import json
import resource
import struct
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import torchpt
from torchpt.cli import main
from torchpt.config import RenderConfig, apply_override, load_render_config
from torchpt.errors import ConfigError, SceneError, TorchptError
from torchpt.input_guard import line_of, split_lines
from torchpt.io.loaders import load_scene
from torchpt.io.mesh import load_mesh
from torchpt.limits import Limits, host_memory_available

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mesh_fixtures import quad_obj  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data"
TINY_YAML = (DATA / "tiny.yaml").read_text()
TINY_TXT = (DATA / "tiny.txt").read_text()
SECRET = "SECRET_TOKEN=hunter2-7f3a"


def scene_with(tmp_path: Path, old: str, new: str, name: str = "s.yaml") -> Path:
    text = TINY_YAML if name.endswith(".yaml") else TINY_TXT
    assert old in text
    p = tmp_path / name
    p.write_text(text.replace(old, new, 1))
    return p


def refused(path: Path, error=SceneError, limit_s: float = 5.0, **kw) -> TorchptError:
    t0 = time.perf_counter()
    with pytest.raises(error) as info:
        load_scene(path, **kw)
    assert time.perf_counter() - t0 < limit_s
    assert str(path) in str(info.value)
    return info.value


# -- 1. YAML in scene files, config files and --set --------------------------------------------
@pytest.mark.parametrize("value, words, line", [
    ("[" * 1000 + "]" * 1000, "nest", 18),
    ("&r [1, *r, 1]", "recursive alias *r", 18),
    ("1" + "0" * 5000, "an integer of 5001 digits is too large", 18),
    ("!!python/object/apply:os.system ['echo owned']", "the tag '!!python/object/apply:os.system' is not allowed", 18),
    ("[0.5, 0.5, 1.0e+400]", "beyond the float range", 18),
])
def test_bad_yaml_values_in_a_material_name_key_and_line(tmp_path, value, words, line):
    e = refused(scene_with(tmp_path, "color: [0.5, 0.5, 0.5]", f"color: {value}"))
    assert words in str(e) and e.line == line
    if "integer" in words or "float" in words:
        assert "materials.grey.color" in str(e)


def test_a_recursive_alias_as_a_type_is_refused(tmp_path):
    e = refused(scene_with(tmp_path, "type: diffuse", "type: &r [1, *r]"))
    assert "recursive alias" in str(e) and e.line == 17


def test_roughness_of_an_integer_past_every_float_is_refused(tmp_path):
    e = refused(scene_with(tmp_path, "type: diffuse\n    color: [0.5, 0.5, 0.5]",
                           "type: pbr\n    roughness: 1" + "0" * 400))
    assert "materials.grey.roughness" in str(e) and e.line == 18
    from torchpt.materials.registry import MATERIAL_TYPES  # the registry alone, as the builder uses it

    with pytest.raises(ValueError, match="beyond"):
        MATERIAL_TYPES["pbr"].params["roughness"].check(10**400)


def test_yaml_1e400_is_beyond_the_float_range(tmp_path):
    e = refused(scene_with(tmp_path, "fov_y: 60", "fov_y: 1e400"))
    assert "camera.fov_y" in str(e) and "beyond the float range" in str(e) and e.line == 7


# -- 2. exploding aliases and huge lists ---------------------------------------------------------
def _laughs(levels: int = 9) -> str:
    out = "    base: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n"
    for i in range(1, levels + 1):
        out += f"    l{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]\n"
    return out


def test_billion_laughs_inside_a_material_stops_at_the_bound(tmp_path):
    p = scene_with(tmp_path, "    color: [0.5, 0.5, 0.5]\n", "    color: [0.5, 0.5, 0.5]\n" + _laughs())
    e = refused(p, limit_s=1.0)
    assert "more than 100000 values" in str(e) and e.line is not None


def test_a_million_element_list_is_refused_quickly_and_small(tmp_path):
    p = scene_with(tmp_path, "color: [0.5, 0.5, 0.5]", "color: [" + ", ".join(["1"] * 1_000_000) + "]")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    e = refused(p, limit_s=10.0)  # 2.2 s on a loaded 2-core box; far below the old 50 s
    grown_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert "more than 100000 values" in str(e) and e.line == 18
    assert grown_mib < 300  # the old reader took 1 GB
    # The bound is a limit like the others: raised, the file reads (and fails later, on its meaning).
    p = scene_with(tmp_path, "color: [0.5, 0.5, 0.5]", "color: [" + ", ".join(["1"] * 150_000) + "]")
    with pytest.raises(SceneError, match="more than 100000 values"):
        load_scene(p)
    with pytest.raises(SceneError, match="expected 3 values"):
        load_scene(p, limits=Limits(max_yaml_nodes=200_000))


def test_config_files_and_overrides_take_the_same_bounds(tmp_path):
    cfg = tmp_path / "c.yaml"
    cases = {"render:\n  spp: " + "[" * 1000 + "]" * 1000: "nest",
             "render:\n  spp: &r [1, *r]": "recursive alias",
             "render:\n  spp: 1" + "0" * 5000: "5001 digits",
             "render:\n  spp: !!python/object/apply:os.system [x]": "is not allowed",
             _laughs().replace("    ", ""): "more than 100000 values"}
    for text, words in cases.items():
        cfg.write_text(text)
        with pytest.raises(ConfigError, match=words) as info:
            load_render_config(cfg)
        assert str(info.value).startswith(f"{cfg}:")
    for value, words in (("1" * 5000, "5000 digits"), ("&r [1, *r]", "recursive alias"),
                         ("!!python/name:os.system", "is not allowed"), ("1e400", "invalid value")):
        with pytest.raises(ConfigError, match=words) as info:
            apply_override(RenderConfig(), f"render.spp={value}")
        assert len(str(info.value)) < 400  # a 5000-digit value is not echoed whole


def test_a_bad_config_value_names_the_key_and_line(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("scene: cornell\nrender:\n  spp: 4\n  accel: warp-drive\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:4: render: unknown accel 'warp-drive'"):
        load_render_config(cfg)
    cfg.write_text("scene: cornell\nrender:\n  limits:\n    max_depht: 3\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:4: unknown key 'render\.limits\.max_depht'"):
        load_render_config(cfg)


# -- 3. glTF JSON nested deeply --------------------------------------------------------------------
def test_deep_gltf_json_is_a_scene_error(tmp_path):
    g = tmp_path / "deep.gltf"
    g.write_text('{"asset": {"version": "2.0"}, "extras": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(SceneError, match="nests too deeply") as info:
        load_mesh(g)
    assert info.value.path == str(g)


# -- 4. file contents never leak ------------------------------------------------------------------
def _messages(fn) -> str:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fn()
            err = ""
        except TorchptError as e:
            err = str(e)
    return err + "\n".join(str(w.message) for w in caught)


@pytest.mark.parametrize("library", [
    f"{SECRET}\nroot:x:0:0:root:/root:/bin/bash\n",                           # not an MTL at all
    f"newmtl red\nKd 1 0 0\n{SECRET}\nPASSWORD=xyz AWS_SECRET=abc\n",          # unknown statements
    f"newmtl red\nKd 1 {SECRET} 0\n",                                         # a bad number
    f"newmtl red\nmap_Kd -o {SECRET} 1 1 tex.png\nmap_bump -imfchan {SECRET} h.png\n",   # odd options
])
@pytest.mark.parametrize("own_material", [True, False])
def test_a_named_file_is_never_quoted(tmp_path, library, own_material):
    obj = quad_obj(tmp_path, library)
    material = "material: grey" if own_material else "material: from_file"
    p = scene_with(tmp_path, "  - type: sphere\n    material: grey",
                   f"  - type: mesh\n    file: {obj.name}\n    {material}")
    out = _messages(lambda: torchpt.render(load_scene(p), spp=1, settings={"max_depth": 1}))
    assert SECRET.split("=")[1] not in out and "hunter2" not in out and "root:x" not in out
    assert "xyz" not in out and "abc" not in out
    if own_material:  # the scene's own material: the library is not even an error
        assert "cannot use" not in out


def test_trimesh_errors_are_not_quoted(tmp_path):
    ply = tmp_path / "m.ply"
    ply.write_text(f"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                   f"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                   f"0 0 0\n{SECRET} 0 0\n0 1 0\n3 0 1 2\n")
    err = _messages(lambda: load_mesh(ply))
    assert str(ply) in err and "hunter2" not in err


# -- 5. DEPTH is bounded; Ctrl-C says what happened ------------------------------------------------
def test_depth_past_the_limit_is_refused_naming_the_line(tmp_path):
    e = refused(scene_with(tmp_path, "DEPTH 3", "DEPTH 1000000000", "s.txt"))
    assert e.line == 24 and "above the limit of 1024" in str(e) and "render.limits.max_depth" in str(e)
    load_scene(tmp_path / "s.txt", limits=Limits(max_depth=10**9))  # the limit is the config's to raise
    e = refused(scene_with(tmp_path, "depth: 3", "depth: 5000"))
    assert e.line == 11
    with pytest.raises(ConfigError, match="max_depth is 5000, above the limit of 1024"):
        torchpt.render(load_scene(DATA / "tiny.yaml"), spp=1, settings={"max_depth": 5000})


def test_ctrl_c_before_the_first_batch_says_nothing_was_written(tmp_path, monkeypatch, capsys):
    import torchpt.io.loaders as loaders

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(loaders, "load_scene", interrupted)
    monkeypatch.setattr(torchpt, "load_scene", interrupted, raising=False)
    assert main(["render", str(DATA / "tiny.yaml"), "--out", str(tmp_path), "--no-progress"]) == 130
    assert "nothing written" in capsys.readouterr().err
    assert not [f for f in tmp_path.iterdir() if f.suffix in (".exr", ".png")]


# -- 6. lines count as editors count them ----------------------------------------------------------
def test_txt_lines_ignore_form_feeds_and_unicode_separators(tmp_path):
    assert split_lines("a\x0cb\x85c\u2028d\x1ee\r\nf\rg\nh") == ["a\x0cb\x85c\u2028d\x1ee", "f", "g", "h"]
    assert line_of(b"a\r\nb\rc\nd", 7) == 4
    # A form feed and a U+2028 inside a comment shift no line: the bad value is still on line 21.
    text = TINY_TXT.replace("// tiny", "// tiny\x0c\u2028\x85").replace("RES 64 48", "RES 64 0")
    p = tmp_path / "s.txt"
    p.write_text(text, encoding="utf-8")
    e = refused(p)
    assert e.line == 21 and "RES values must be > 0" in str(e)


# -- 7. sizes from headers, before allocating -----------------------------------------------------
def test_binary_obj_is_named_as_such(tmp_path):
    obj = tmp_path / "bin.obj"
    obj.write_bytes(b"v 0 0 0\nv 1 0 0\n\xff\xfe\x00garbage\x80\nf 1 2 3\n")
    with pytest.raises(SceneError, match="not a text OBJ") as info:
        load_mesh(obj)
    assert info.value.line == 3
    obj.write_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\n\xe9t\xe9\nf 1 2 3\n")
    with pytest.raises(SceneError, match="not UTF-8 text") as info:
        load_mesh(obj)
    assert info.value.line == 4


def test_stl_header_claiming_50m_triangles_is_refused_before_reading(tmp_path):
    stl = tmp_path / "big.stl"
    stl.write_bytes(b"\0" * 80 + struct.pack("<I", 50_000_000) + b"\0" * 500)
    with pytest.raises(SceneError, match="declares 50000000 triangles") as info:
        load_mesh(stl)
    assert info.value.path == str(stl)
    # A consistent header past the limit: refused by the limit, named.
    stl.write_bytes(b"\0" * 80 + struct.pack("<I", 100) + b"\0" * 5000)
    with pytest.raises(SceneError, match="max_triangles"):
        load_mesh(stl, Limits(max_triangles=50))


def test_ply_face_count_past_the_limit(tmp_path):
    ply = tmp_path / "m.ply"
    ply.write_text("ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                   "property float z\nelement face 50000000\nproperty list uchar int vertex_indices\nend_header\n")
    with pytest.raises(SceneError, match=r"50000000, above the limit of 33554432 .*max_triangles"):
        load_mesh(ply)


def test_a_huge_texture_names_the_file_and_the_size(tmp_path):
    from torchpt.io.images import write_image

    tex = tmp_path / "t.exr"
    write_image(tex, np.full((64, 80, 3), 0.5, np.float32))
    p = scene_with(tmp_path, "color: [0.5, 0.5, 0.5]", "color: [0.5, 0.5, 0.5]\n    textures: {base_color: t.exr}")
    with pytest.raises(SceneError, match=r"t\.exr.*80x64.*above the limit of 1000 .*max_texture_pixels") as info:
        load_scene(p, limits=Limits(max_texture_pixels=1000))
    assert info.value.line == 19


def test_free_memory_reads_the_address_space_limit():
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    free = host_memory_available()
    assert free is None or free > 0
    # In a child process (the limit cannot be raised again): a 2 GiB address-space cap bounds it.
    import subprocess

    code = ("import resource; from torchpt.limits import host_memory_available as f; "
            "resource.setrlimit(resource.RLIMIT_AS, (2**33, resource.RLIM_INFINITY)); print(f())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert int(out) < 2**33


# -- 8. non-finite output --------------------------------------------------------------------------
def test_a_1e38_base_colour_texture_is_clamped_and_every_output_finite(tmp_path):
    from torchpt.io.images import read_image, write_image

    tex = tmp_path / "hot.exr"
    write_image(tex, np.full((4, 4, 3), 1e38, np.float32))
    p = scene_with(tmp_path, "color: [0.5, 0.5, 0.5]", "color: [0.5, 0.5, 0.5]\n    textures: {base_color: hot.exr}")
    with pytest.warns(UserWarning, match=r"hot\.exr.*clamped to 1"):
        scene = load_scene(p)
    r = torchpt.render(scene, spp=2, settings={"max_depth": 2})
    written = torchpt.save(r, tmp_path / "out", "hot")
    for f in written:
        if f.suffix == ".exr":
            assert np.isfinite(read_image(f)).all(), f


# -- 9. errors with their line --------------------------------------------------------------------
def test_invalid_utf8_names_the_line_of_the_bad_byte(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_bytes(TINY_YAML.replace("name: tiny", "name: t\xe9ny").encode("latin-1"))
    e = refused(p)
    assert e.line == 2 and "not UTF-8" in str(e)
    p = tmp_path / "s.txt"
    p.write_bytes(TINY_TXT.replace("FILE tiny", "FILE t\xe9ny").encode("latin-1"))
    assert refused(p).line == 25


@pytest.mark.parametrize("name, text", [("e.yaml", ""), ("e.yaml", "\n  \n"), ("e.yaml", "# only a comment\n"),
                                        ("e.txt", ""), ("e.txt", "// only a comment\n")])
def test_an_empty_file_is_refused_on_line_1(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    assert refused(p).line == 1


def test_the_extent_check_names_the_objects(tmp_path):
    p = scene_with(tmp_path, "    translate: [0, 2, 0]\n    scale: [1, 0.1, 1]",
                   "    translate: [0, 3.0e+12, 0]\n    scale: [1.0e+12, 1.0e+12, 1.0e+12]\n    name: far away")
    with pytest.raises(SceneError, match=r"'far away' along y\) is .* wide") as info:
        torchpt.render(load_scene(p), spp=1)
    assert info.value.path == str(p)


# -- 10. housekeeping -----------------------------------------------------------------------------
def test_yaml_loads_keep_no_state_between_them(tmp_path):
    import torchpt.io.yaml_scene as ys

    assert not any(isinstance(v, __import__("yaml").constructor.BaseConstructor) for v in vars(ys).values())


def test_deep_gltf_and_bad_json_values_stay_scene_errors(tmp_path):
    g = tmp_path / "m.gltf"
    doc = {"asset": {"version": "2.0"}, "accessors": [{"count": 10**400}]}
    g.write_text(json.dumps(doc).replace(str(10**400), "1" + "0" * 5000))
    with pytest.raises(SceneError) as info:
        load_mesh(g)
    assert info.value.path == str(g) and "10000" not in str(info.value)
