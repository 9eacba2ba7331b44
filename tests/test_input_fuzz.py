"""Properties of bad input, by mutation: a corrupted scene, mesh, config or image either
works (and then renders a finite image) or fails with one :class:`TorchptError` (the CLI:
exit status 2 and a one-line message) that names the file. Never another exception (a
deep traceback), and never a NaN or Inf pixel.

The corruptions are what hand-edited files get wrong: a number replaced by an extreme
or non-finite one, a token replaced by a keyword or stray punctuation, a value of the
wrong type, a line deleted, duplicated or moved, the file cut short; for glTF, a JSON
value replaced or a key deleted; for the denoiser, an input swapped for a wrong image.

Every test is derandomized (the same examples on every run, so CI cannot pass or fail
by luck). ``TORCHPT_FUZZ_EXAMPLES=N`` runs N random examples per test instead, for a
campaign (docs/ACCURACY.md §5); what a campaign finds is kept below as an example.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import os
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings, strategies as st

import torchpt
from torchpt.cli import main
from torchpt.errors import TorchptError
from torchpt.io.loaders import load_scene

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
BUILTIN = ROOT / "torchpt" / "io" / "builtin"


def fuzz(examples: int):
    """Hypothesis settings with ``examples`` derandomized examples; with
    ``TORCHPT_FUZZ_EXAMPLES=N`` in the environment, N random ones instead (a campaign:
    ``--hypothesis-seed=S`` repeats one)."""
    campaign = os.environ.get("TORCHPT_FUZZ_EXAMPLES")
    return settings(max_examples=int(campaign or examples), deadline=None, derandomize=not campaign, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


# -- mutations of text files ------------------------------------------------------------------
NUMBERS = ["nan", "inf", "-inf", "-1", "0", "-0", "1e40", "1e-40", "1e308", "-1e308", "2", "1e5", "0.999999",
           "1.0000001", "-0.5", "1e-8", "3.5", "7", ".5e1", "1_0", "0x10", ".nan", ".inf", "-.inf", "1.0e+40",
           "3e38", "1e-45"]
TOKENS = NUMBERS + ["abc", "", "[", "]", "{", "}", ":", "- ", "null", "true", "[1, 2]", "[nan, 0, 0]",
                    "MATERIAL", "OBJECT", "CAMERA", "cube", "sphere", "mesh", "'x'"]
VALUES = NUMBERS + ["abc", "", "null", "true", "false", "{}", "[]", "[1, 2]", "[8, 8, 8]", "'8x8'", "8x0",
                    "99999999999", "cuda", "cpu", "cuda:7", "float16", "[cornell, 1]", "{a: 1}"]
_NUMBER = re.compile(r"(?<![\w.])-?\d*\.?\d+(e-?\d+)?(?![\w.])")
_KEY_VALUE = re.compile(r"^(\s*[\w-]+:)\s*(\S.*?)(\s+#.*)?$")


@st.composite
def mutated_lines(draw, text: str, ops: tuple[str, ...] = ("number", "number", "number", "token", "delete",
                                                             "duplicate", "move", "cut")) -> str:
    """``text`` with one to three line-level corruptions drawn from ``ops``; "value"
    replaces the value of a ``key: value`` line (YAML)."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        if not lines:
            break
        op = draw(st.sampled_from(ops))
        i = draw(st.integers(0, len(lines) - 1))
        numbers = [(a, m.span()) for a, line in enumerate(lines) for m in _NUMBER.finditer(line)]
        keyed = [a for a, line in enumerate(lines) if _KEY_VALUE.match(line) and not line.lstrip().startswith("#")]
        if op == "number" and numbers:
            a, (b, c) = draw(st.sampled_from(numbers))
            lines[a] = lines[a][:b] + draw(st.sampled_from(NUMBERS)) + lines[a][c:]
        elif op == "value" and keyed:
            a = draw(st.sampled_from(keyed))
            lines[a] = _KEY_VALUE.match(lines[a]).group(1) + " " + draw(st.sampled_from(VALUES))
        elif op == "token":
            toks = lines[i].split(" ")
            toks[draw(st.integers(0, len(toks) - 1))] = draw(st.sampled_from(TOKENS))
            lines[i] = " ".join(toks)
        elif op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[draw(st.integers(0, len(lines) - 1))])
        elif op == "move":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "cut":
            lines = lines[:i]
    return "\n".join(lines) + "\n"


def load_and_render(path: Path) -> str | None:
    """Load the scene at ``path`` and render 1 spp at depth 3; None if it rendered, else the
    error (which must name ``path``). Asserts the image is finite and >= 0, and so is every
    G-buffer image (written next to it, and the denoiser's guides)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a warning (a degenerate triangle, say) is a fine outcome
        try:
            scene = load_scene(path)
            result = torchpt.render(scene, spp=1, settings={"max_depth": 3})  # (a scene too wide for float32)
        except TorchptError as e:
            assert str(path) in str(e), f"the error does not name the file: {e}"
            return str(e)
    assert_finite(result)
    return None


def assert_finite(result) -> None:
    """The image is finite and >= 0, and so is every G-buffer image."""
    assert torch.isfinite(result.color).all(), "non-finite pixels"
    assert (result.color >= 0).all()
    for name, image in result.aovs.items():
        assert torch.isfinite(image).all(), f"non-finite {name} pixels"


def run_cli(argv: list[str]) -> tuple[int, str]:
    """``torchpt argv`` in-process: (exit status, stderr). Any exception fails the test."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse: a bad option value
            rc = e.code
    assert rc in (0, 2), (rc, err.getvalue())
    if rc == 2:
        assert "error" in err.getvalue() and "Traceback" not in err.getvalue(), err.getvalue()
    return rc, err.getvalue()


# -- scenes -----------------------------------------------------------------------------------
# Small images, so that every scene that loads is also rendered.
SCENES = {
    "tiny.txt": (DATA / "tiny.txt").read_text().replace("RES 64 48", "RES 8 6"),
    "tiny.yaml": (DATA / "tiny.yaml").read_text().replace("[64, 48]", "[8, 6]"),
    "cornell-spheres.yaml": (BUILTIN / "cornell-spheres.yaml").read_text().replace("[384, 384]", "[8, 8]"),
}


@st.composite
def corrupted_scene(draw):
    name = draw(st.sampled_from(sorted(SCENES)))
    return name, draw(mutated_lines(SCENES[name]))


# The @example's are corruptions that once got through (a value that fits float64 but not
# the float32 scene: inf emission, an inf sphere radius).
@fuzz(200)
@given(case=corrupted_scene())
@example(case=("tiny.txt", SCENES["tiny.txt"].replace("RGB 1 1 1", "RGB 1.0e+40 1 1")))
@example(case=("tiny.txt", SCENES["tiny.txt"].replace("SCALE 1 1 1", "SCALE 1 1 -1e308")))
@example(case=("tiny.yaml", SCENES["tiny.yaml"].replace("emission: [5, 5, 5]", "emission: [5, 1.0e+40, 5]")))
def test_corrupted_scene_renders_finite_or_names_the_file(tmp_path, case):
    name, text = case
    path = tmp_path / name
    path.write_text(text)
    load_and_render(path)


# -- images a scene reads: textures and the background -----------------------------------------
IMAGE_SCENE = SCENES["tiny.yaml"].replace(
    "    emission: [5, 5, 5]", "    emission: [5, 5, 5]\n    textures: {emission: glow.exr}").replace(
    "    color: [0.5, 0.5, 0.5]", "    color: [0.5, 0.5, 0.5]\n    textures: {base_color: wood.png, normal: bumps.exr}"
) + "background: {image: sky.exr, scale: 2}\n"
TEXELS = [float("nan"), float("inf"), -float("inf"), -1.0, 0.0, 1e-45, 0.5, 1.0, 6e4, 1e15, 1e16, 3e38]


@st.composite
def corrupted_image(draw) -> bytes | np.ndarray:
    """An image's contents: a few texels of extreme values in an odd shape, or bytes that are not an image."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.sampled_from([b"", b"\x76\x2f\x31\x01garbage", b"\x89PNG\r\n\x1a\n"]))
    h, w, c = draw(st.integers(1, 4)), draw(st.integers(1, 4)), draw(st.sampled_from([1, 2, 3, 4]))
    base = draw(st.sampled_from([0.0, 0.5, 1.0]))
    img = np.full((h, w, c), base, np.float32)
    for _ in range(draw(st.integers(0, 3))):
        img[draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1)), draw(st.integers(0, c - 1))] = \
            draw(st.sampled_from(TEXELS))
    return img


@fuzz(100)
@given(data=st.data())
def test_corrupted_texture_or_background_renders_finite_or_names_the_scene(tmp_path_factory, data):
    from torchpt.io.images import write_image

    work = tmp_path_factory.mktemp("images")
    images = {"glow.exr": np.ones((2, 2, 3), np.float32), "wood.png": np.full((2, 2, 3), 0.5, np.float32),
              "bumps.exr": np.tile(np.float32([0.5, 0.5, 1.0]), (2, 2, 1)), "sky.exr": np.full((2, 4, 3), 0.2, np.float32)}
    for name in data.draw(st.lists(st.sampled_from(sorted(images)), min_size=1, max_size=2, unique=True)):
        images[name] = data.draw(corrupted_image())
    for name, content in images.items():
        if isinstance(content, bytes):
            (work / name).write_bytes(content)
        else:
            write_image(work / name, content, finite=False)
    (work / "scene.yaml").write_text(IMAGE_SCENE)
    load_and_render(work / "scene.yaml")


# -- meshes: OBJ + MTL, glTF ------------------------------------------------------------------
MTL = ("newmtl red\nKd 1 0 0\nKe 0 0 0\nmap_Kd tex.png\n\n"
       "newmtl shiny\nKd 0.2 0.3 0.4\nKs 0.5 0.5 0.5\nNs 98\nd 1\nNi 1.5\nnorm normal.png\n")
MESH_SCENE = """name: m
camera: {eye: [1, 1, 4], lookat: [1, 1, 0], up: [0, 1, 0], fov_y: 60, resolution: [8, 8]}
render: {spp: 1, depth: 3}
materials:
  light: {type: emitter, emission: [5, 5, 5]}
objects:
  - {type: sphere, material: light, translate: [0, 3, 3], scale: 0.5}
  - {type: mesh, file: FILE, material: from_file}
"""
JSON_VALUES = [float("nan"), float("inf"), -1, 0, 1e40, 1e-40, 2, 100, -0.5, 3.5, "abc", None, [], {}, [1, 2],
               True, 10**20, 65535]


@pytest.fixture(scope="module")
def mesh_files(tmp_path_factory):
    from mesh_fixtures import quad_obj, textured_gltf, write_png

    folder = tmp_path_factory.mktemp("meshes")
    write_png(folder / "tex.png", [[[1, 0, 0], [0, 1, 0]]])
    write_png(folder / "normal.png", [[[0.5, 0.5, 1]]])
    obj = quad_obj(folder, MTL).read_text()
    gltf = json.loads(textured_gltf(folder).read_text())
    return folder, obj, gltf


def _json_paths(o, path=()):
    if isinstance(o, dict):
        for k, v in o.items():
            yield from _json_paths(v, path + (k,))
    elif isinstance(o, list):
        for k, v in enumerate(o):
            yield from _json_paths(v, path + (k,))
    if path and path[0] != "buffers":
        yield path


@st.composite
def corrupted_gltf(draw, doc: dict) -> dict:
    d = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 2))):
        p = draw(st.sampled_from(list(_json_paths(d))))
        parent = d
        for k in p[:-1]:
            parent = parent[k]
        if isinstance(parent, dict) and draw(st.booleans()) and draw(st.booleans()):
            del parent[p[-1]]
        else:
            parent[p[-1]] = draw(st.sampled_from(JSON_VALUES))
    return d


@fuzz(100)
@given(data=st.data())
def test_corrupted_mesh_renders_finite_or_names_the_scene(mesh_files, data):
    folder, obj, gltf = mesh_files
    work = folder / "case"
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(folder, work, ignore=shutil.ignore_patterns("case", "regression"))
    kind = data.draw(st.sampled_from(["obj", "mtl", "gltf"]))
    if kind == "obj":
        (work / "quads.obj").write_text(data.draw(mutated_lines(obj)))
    elif kind == "mtl":
        (work / "quads.mtl").write_text(data.draw(mutated_lines(MTL)))
    else:
        (work / "model.gltf").write_text(json.dumps(data.draw(corrupted_gltf(gltf))))
    scene = work / "scene.yaml"
    scene.write_text(MESH_SCENE.replace("FILE", "model.gltf" if kind == "gltf" else "quads.obj"))
    load_and_render(scene)


# Corruptions that once got through, each a (JSON path, value) into the glTF.
@pytest.mark.parametrize("where, value", [(("accessors", 1, "componentType"), float("inf"))])
def test_gltf_values_that_once_got_through_name_the_scene(mesh_files, where, value):
    folder, _, gltf = mesh_files
    work = folder / "regression"
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(folder, work, ignore=shutil.ignore_patterns("case", "regression"))
    doc = copy.deepcopy(gltf)
    parent = doc
    for k in where[:-1]:
        parent = parent[k]
    parent[where[-1]] = value
    (work / "model.gltf").write_text(json.dumps(doc))
    (work / "scene.yaml").write_text(MESH_SCENE.replace("FILE", "model.gltf"))
    assert load_and_render(work / "scene.yaml") is not None, "the corrupted glTF loaded"


# -- the scene-building API ------------------------------------------------------------------
EXTREMES = [float("nan"), float("inf"), -float("inf"), 0.0, 1.0, -1.0, 0.5, 2.0, 1e-45, 1e20, -1e20, 1e38, 3e38]
QUAD_V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
QUAD_F = np.array([[0, 1, 2], [0, 2, 3]])


@st.composite
def odd_array(draw, rows: int, cols: int, ints: bool = False) -> np.ndarray:
    """An array of about (rows, cols) values: sometimes a row or column too many or few."""
    r, c = draw(st.sampled_from([0, 1, rows, rows + 1])), draw(st.sampled_from([cols, cols, cols - 1, cols + 1]))
    pool = [0, 1, 2, 3, -1, 4, 99] if ints else EXTREMES
    values = draw(st.lists(st.sampled_from(pool), min_size=r * c, max_size=r * c))
    dtype = draw(st.sampled_from([np.int64, np.int32, np.float32])) if ints else np.float64
    return np.array(values, dtype=dtype).reshape(r, c)


@st.composite
def builder_case(draw) -> tuple[str, dict]:
    """(what, add_mesh keyword arguments or {"matrix": sphere to_world}) with one corruption."""
    what = draw(st.sampled_from(["vertex", "vertices", "faces", "normals", "uvs", "tangents", "to_world",
                                 "material", "sphere"]))
    kw = dict(vertices=QUAD_V.copy(), faces=QUAD_F.copy(), to_world=None)
    matrix = np.eye(4)
    matrix[draw(st.integers(0, 3)), draw(st.integers(0, 3))] = draw(st.sampled_from(EXTREMES))
    if what == "vertex":
        kw["vertices"][draw(st.integers(0, 3)), draw(st.integers(0, 2))] = draw(st.sampled_from(EXTREMES))
    elif what in ("vertices", "normals"):
        kw[what] = draw(odd_array(4, 3))
    elif what == "faces":
        kw["faces"] = draw(odd_array(2, 3, ints=True))
    elif what == "uvs":
        kw["uvs"] = draw(odd_array(4, 2))
    elif what == "tangents":
        kw["uvs"] = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)
        kw["tangents"] = draw(odd_array(4, 4))
    elif what == "to_world":
        kw["to_world"] = matrix
    elif what == "sphere":
        kw = {"matrix": matrix}
    elif what == "material":
        kw["material"] = draw(st.sampled_from([-1, 2, 99, 1.5, "x", None, [0, 1], [1, 1, 1]]))
    return what, kw


_ZERO_LAST_ROW = np.diag([1.0, 1.0, 1.0, 0.0])
_HUGE_QUAD = QUAD_V * 1e20


@fuzz(100)
@given(case=builder_case())
@example(case=("sphere", {"matrix": _ZERO_LAST_ROW}))  # torch's LinAlgError from the 4x4 inverse
@example(case=("vertices", {"vertices": _HUGE_QUAD, "faces": QUAD_F, "to_world": None}))  # a NaN normal
@example(case=("to_world", {"vertices": QUAD_V, "faces": QUAD_F, "to_world": np.diag([1e13, 1e13, 1, 1])}))
def test_builder_arguments_render_finite_or_raise_a_value_error(case):
    """What a script passes to :class:`SceneBuilder` (a quad with one corrupted argument,
    or a sphere with one corrupted matrix entry) is refused at the call or at render with
    a ValueError, TypeError or TorchptError, or renders finite (image and G-buffer). The
    examples are what once got through: a NaN G-buffer normal of a huge triangle, a
    triangle that vanished from a float32 scene 2e13 wide, a LinAlgError from a matrix's
    last row."""
    from torchpt.camera import Camera
    from torchpt.scene_builder import SceneBuilder

    what, kw = case
    b = SceneBuilder()
    b.camera = Camera(eye=(0, 0, 5), lookat=(0, 0, 0), up=(0, 1, 0), fov_y=60, width=6, height=6)
    light = b.add_material("emitter", emission=5.0)
    grey = b.add_material("diffuse", color=0.5)
    b.add_sphere(torch.tensor([[0.3, 0, 0, 0], [0, 0.3, 0, 2.0], [0, 0, 0.3, 0], [0, 0, 0, 1.0]]), light)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if what == "sphere":
                b.add_sphere(torch.tensor(kw["matrix"]), grey)
            else:
                b.add_mesh(**{"material": grey, **kw})
            result = torchpt.render(b.build(), spp=1, settings={"max_depth": 3})
        except (ValueError, TypeError, TorchptError) as e:
            assert str(e), "an error without a message"
            return
    assert_finite(result)
    m = kw.get("to_world")
    if m is not None and np.count_nonzero(m - np.diag(np.diag(m))) == 0 and m[0, 0] == m[1, 1] >= 1:
        # a quad only made larger in its plane must stay in view (a needle is dropped, warned)
        assert (result.aovs["material"] == 1).any(), "the quad vanished from the image"


# -- configs ----------------------------------------------------------------------------------
RENDER_CONFIG = ((ROOT / "configs" / "render" / "default.yaml").read_text()
                 .replace("resolution: null", "resolution: [8, 8]").replace("spp: null ", "spp: 1 ")
                 .replace("max_depth: null", "max_depth: 2"))
CONFIG_OPS = ("value", "value", "value", "value", "delete", "duplicate")


@fuzz(40)
@given(text=mutated_lines(RENDER_CONFIG, CONFIG_OPS))
@example(text=RENDER_CONFIG.replace("scene: cornell", "scene: [8, 8]"))
@example(text=RENDER_CONFIG.replace("seed: 0", "seed: 1.0e+40"))
@example(text=RENDER_CONFIG.replace("spp: 1 ", "spp: 1.0e+40 "))
def test_corrupted_render_config_renders_or_is_a_one_line_error(tmp_path, text):
    if re.search(r"spp: 100000\b", text):
        return  # a valid request for a long render, not bad input
    path = tmp_path / "render.yaml"
    path.write_text(text)
    out = tmp_path / "out"
    shutil.rmtree(out, ignore_errors=True)
    rc, err = run_cli(["render", "--config", str(path), "--set", f"output.out={out}", "--no-progress"])
    if rc == 2 and "output.out" not in err:
        assert len(err.strip().splitlines()) == 1, err


def _job_loaders():
    from torchpt.bench.error import load_bench_config
    from torchpt.training.denoiser import load_train_config
    from torchpt.training.materials import load_fit_config

    jobs = {ROOT / "configs" / "train" / "denoiser.yaml": load_train_config,
            ROOT / "configs" / "train" / "materials.yaml": load_fit_config}
    jobs.update({p: load_bench_config for p in sorted((ROOT / "configs" / "bench").glob("*.yaml"))})
    return jobs


JOBS = _job_loaders()


@st.composite
def corrupted_job(draw):
    source = draw(st.sampled_from(sorted(JOBS)))
    return source, draw(mutated_lines(source.read_text(), CONFIG_OPS))


@fuzz(300)
@given(case=corrupted_job())
@example(case=(ROOT / "configs" / "bench" / "cpu-smoke.yaml",
               (ROOT / "configs" / "bench" / "cpu-smoke.yaml").read_text().replace("spp: [", "spp: cuda\nx: [")))
def test_corrupted_job_config_loads_or_names_the_file(tmp_path, case):
    source, text = case
    path = tmp_path / source.name
    path.write_text(text)
    try:
        JOBS[source](path)
    except TorchptError as e:
        assert str(path) in str(e), f"the error does not name the file: {e}"


# -- hostile input: the families of tests/hostile_inputs.py -----------------------------------
# Each case asserts the four properties of docs/ACCURACY.md §5: only TorchptErrors (no raw
# traceback), done within 20 s, finite outputs, and no message or warning quoting a file
# the scene merely names (every named file carries hostile_inputs.SECRET).
CASE_SECONDS = 20


@contextlib.contextmanager
def hostile_case():
    """Run a case: collects every message (the error, the warnings) in the yielded list and
    fails on a hang past CASE_SECONDS (SIGALRM) or a planted secret in any message."""
    import signal

    from hostile_inputs import SECRET_PARTS

    def hang(*_):
        raise AssertionError(f"the case ran past {CASE_SECONDS} s")

    messages: list[str] = []
    old = signal.signal(signal.SIGALRM, hang)
    signal.alarm(CASE_SECONDS)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                yield messages
            except TorchptError as e:
                messages.append(str(e))
        messages.extend(str(w.message) for w in caught)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    for m in messages:
        assert not any(part in m for part in SECRET_PARTS), f"a named file's content leaked: {m}"


def render_hostile(path: Path, limits=None) -> None:
    """Load and render ``path`` at 1 spp; a refusal must name it; every output file finite."""
    from torchpt.io.images import read_image

    try:
        scene = load_scene(path, limits=limits)
        scene.camera.width, scene.camera.height = 8, 6
        result = torchpt.render(scene, spp=1, settings={"max_depth": 2})
    except TorchptError as e:
        assert str(path) in str(e), f"the error does not name the file: {e}"
        raise
    assert_finite(result)
    for f in torchpt.save(result, path.parent / "out", "r"):
        if f.suffix == ".exr":
            assert np.isfinite(read_image(f)).all(), f


HOSTILE_SOURCES = {"tiny.yaml": SCENES["tiny.yaml"], "tiny.txt": SCENES["tiny.txt"], "render.yaml": RENDER_CONFIG}


@st.composite
def hostile_text(draw):
    from hostile_inputs import HOSTILE_TEXT

    name = draw(st.sampled_from(sorted(HOSTILE_SOURCES)))
    family = draw(st.sampled_from(sorted(HOSTILE_TEXT)))
    pick = lambda options: draw(st.sampled_from(list(options)))  # noqa: E731
    return name, family, HOSTILE_TEXT[family](pick, HOSTILE_SOURCES[name])


@fuzz(24)
@given(case=hostile_text())
def test_hostile_scene_and_config_text(tmp_path, case):
    name, _, data = case
    path = tmp_path / name
    path.write_bytes(data)
    with hostile_case():
        if name == "render.yaml":
            out = tmp_path / "out"
            rc, err = run_cli(["render", "--config", str(path), "--set", f"output.out={out}", "--no-progress"])
            if rc == 2:
                assert str(path) in err or "output.out" in err or "override" in err, err
            for f in out.glob("*.exr") if out.is_dir() else ():
                from torchpt.io.images import read_image

                assert np.isfinite(read_image(f)).all(), f
        else:
            render_hostile(path)


@pytest.mark.parametrize("value", ["1" * 5000, "1.0e+400", "&r [1, *r]", "!!python/name:os.system",
                                   "[" * 1000 + "]" * 1000, "\u2028", "\x00"])
@pytest.mark.parametrize("key", ["render.spp", "render.limits.max_depth", "output.exposure", "scene"])
def test_hostile_set_values(tmp_path, key, value):
    with hostile_case():
        rc, err = run_cli(["render", "--set", f"{key}={value}", "--set", f"output.out={tmp_path}",
                           "--resolution", "4x4", "--spp", "1", "--no-progress"])
        # U+2028 is a YAML line break: the value is empty (null), a valid "use the default"
        assert (rc == 2 or value == "\u2028") and len(err) < 1000, err


@pytest.mark.parametrize("family", ["stl", "stl-consistent", "ply", "obj", "gltf", "png-texture", "png-background"])
def test_header_declared_giant_sizes(tmp_path, family):
    import hostile_inputs as h
    from torchpt.limits import Limits

    limits = None
    if family.startswith("png"):
        h.giant_png(tmp_path)
        extra = ("    textures: {base_color: giant.png}" if family == "png-texture" else None)
        text = SCENES["tiny.yaml"]
        text = (text.replace("    color: [0.5, 0.5, 0.5]", "    color: [0.5, 0.5, 0.5]\n" + extra) if extra
                else text + "background: {image: giant.png}\n")
    else:
        mesh = {"stl": lambda: h.giant_stl(tmp_path, False), "ply": lambda: h.giant_ply(tmp_path),
                "stl-consistent": lambda: h.giant_stl(tmp_path, True), "obj": lambda: h.giant_obj(tmp_path, 2000),
                "gltf": lambda: h.giant_gltf(tmp_path)}[family]()
        if family in ("stl-consistent", "obj"):
            limits = Limits(max_triangles=500)
        text = SCENES["tiny.yaml"].replace("  - type: sphere\n    material: grey",
                                           f"  - type: mesh\n    file: {mesh.name}\n    material: grey")
    path = tmp_path / "s.yaml"
    path.write_text(text)
    with hostile_case() as messages:
        render_hostile(path, limits)
    # ("header claims": OpenImageIO compares a PNG header with the file size itself)
    assert messages and any(w in messages[0] for w in ("above the limit", "declares", "GiB", "header claims")), messages


@fuzz(12)
@given(slot=st.sampled_from(["base_color", "normal", "roughness_metallic", "emission", "background"]),
       value=st.sampled_from(__import__("hostile_inputs").EXTREME_TEXELS))
def test_extreme_texel_values_render_finite_or_are_refused(tmp_path_factory, slot, value):
    import hostile_inputs as h

    work = tmp_path_factory.mktemp("texels")
    h.extreme_texture(work / "t.exr", value)
    text = SCENES["tiny.yaml"]
    if slot == "background":
        text += "background: {image: t.exr}\n"
    else:
        mat = "light" if slot == "emission" else "grey"
        anchor = "    emission: [5, 5, 5]" if mat == "light" else "    color: [0.5, 0.5, 0.5]"
        text = text.replace(anchor, anchor + f"\n    textures: {{{slot}: t.exr}}")
    (work / "s.yaml").write_text(text)
    with hostile_case():
        render_hostile(work / "s.yaml")


@pytest.mark.parametrize("own", [True, False])
def test_named_files_full_of_secrets_are_never_quoted(tmp_path, own):
    import hostile_inputs as h
    from mesh_fixtures import quad_obj, write_png

    write_png(tmp_path / "tex.png", [[[1, 0, 0]]])
    obj = quad_obj(tmp_path, None, extra=f"{h.SECRET}\n")
    h.secret_mtl(tmp_path)
    text = SCENES["tiny.yaml"].replace("  - type: sphere\n    material: grey",
                                       f"  - type: mesh\n    file: {obj.name}\n    material: "
                                       f"{'grey' if own else 'from_file'}")
    (tmp_path / "s.yaml").write_text(text)
    with hostile_case() as messages:
        render_hostile(tmp_path / "s.yaml")
    assert not own or not messages  # the scene's own material: the broken library does not matter


# -- the denoiser's inputs --------------------------------------------------------------------
@pytest.fixture(scope="module")
def denoise_inputs(tmp_path_factory):
    from torchpt.io.images import read_image, write_image

    folder = tmp_path_factory.mktemp("denoise")
    rc, err = run_cli(["render", str(DATA / "tiny.txt"), "--resolution", "8x6", "--spp", "2", "--no-progress",
                       "--out", str(folder)])
    assert rc == 0, err
    c = read_image(folder / "tiny.exr")
    rng = np.random.default_rng(0)
    bad = {"nan": np.where(rng.random(c.shape) < 0.3, np.nan, c), "inf": np.full_like(c, np.inf),
           "other-size": np.ones((12, 10, 3)), "one-channel": c[..., :1], "two-channels": c[..., :2],
           "five-channels": np.concatenate([c, c[..., :2]], -1), "negative": -c, "fp16-max": np.full_like(c, 6e4),
           "fp32-max": np.where(rng.random(c.shape) < 0.5, 3.4e38, -3.4e38),
           "zero": np.zeros_like(c), "one-pixel": np.ones((1, 1, 3))}
    images = [str(folder / f"tiny.{k}.exr") for k in ("albedo", "normal", "position", "variance", "depth", "material")]
    for k, v in bad.items():
        write_image(folder / f"{k}.exr", np.ascontiguousarray(v, dtype=np.float32), finite=False)
        images.append(str(folder / f"{k}.exr"))
    (folder / "garbage.exr").write_bytes(b"\x76\x2f\x31\x01garbage")
    (folder / "empty.exr").write_bytes(b"")
    images += [str(folder / "garbage.exr"), str(folder / "empty.exr"), str(folder / "tiny.png"),
               str(folder / "missing.exr"), str(folder)]
    return folder, images


DENOISE_FLAGS = ["--filter-size", "--levels", "--phi-color", "--phi-normal", "--phi-position", "--color-decay",
                 "--sigma-luminance", "--device", "--exposure"]
DENOISE_VALUES = ["nan", "inf", "-1", "0", "1e40", "abc", "", "1.5", "3", "100", "262142", "17", "-0", "1e-45",
                  "cuda:3", "2"]


@fuzz(80)
@given(data=st.data())
def test_denoise_with_wrong_inputs_is_finite_or_a_one_line_error(denoise_inputs, data):
    from torchpt.io.images import read_image

    folder, images = denoise_inputs
    inputs = {"color": str(folder / "tiny.exr"), "--normal": str(folder / "tiny.normal.exr"),
              "--position": str(folder / "tiny.position.exr")}
    for key in ("--albedo", "--variance"):
        if data.draw(st.booleans()):
            inputs[key] = str(folder / f"tiny.{key[2:]}.exr")
    for key in data.draw(st.lists(st.sampled_from(sorted(inputs)), max_size=2)):
        inputs[key] = data.draw(st.sampled_from(images))
    out = folder / "out" / "d.exr"
    shutil.rmtree(out.parent, ignore_errors=True)
    argv = ["denoise", inputs.pop("color"), *[x for kv in inputs.items() for x in kv], "--out", str(out)]
    for flag in data.draw(st.lists(st.sampled_from(DENOISE_FLAGS), max_size=2)):
        argv += [flag, data.draw(st.sampled_from(DENOISE_VALUES))]
    if data.draw(st.booleans()):
        argv.append("--half")
    rc, _ = run_cli(argv)
    if rc == 0:
        assert np.isfinite(read_image(out)).all()
