"""The CUDA path tracer's plain-text ``.txt`` scene format -> :class:`~torchpt.scene.Scene`.

The contract is ``docs/scene-format-txt.md`` (summarised in ``docs/scenes.md``).
Loading runs in two phases:

1. *parse*: split the file into blocks (``MATERIAL <id>``, ``CAMERA``,
   ``OBJECT <id>``, ``BACK <id>``), check every keyword, value count, number and range,
   and keep the line number of everything;
2. *build*: feed the records to a :class:`~torchpt.scene_builder.SceneBuilder`. Its
   ``ValueError`` becomes a :class:`SceneError` with the file and the line of the
   keyword responsible.

Because objects are built after the whole file is read, an object may name a
material defined later in the file (the original program allowed that too).

Choices where the contract is silent (all documented in ``docs/scenes.md``):

* all seven base MATERIAL keywords are required, in any order; texture keywords are
  optional and may appear anywhere in the block;
* CAMERA needs RES, FOVY, ITERATIONS, DEPTH, FILE, EYE, LOOKAT and UP; APERTURE and
  FOCALDIST are optional;
* an OBJECT needs its shape line, ``material``, TRANS, ROTAT and SCALE; a mesh object may
  add ``FILEMATERIALS`` (torchpt's extension): its faces keep the file's own materials
  (MTL, glTF) and ``material`` covers only the faces the file gives none;
* a block keyword directly after a block (no blank line in between) also ends it;
* a keyword given twice in one block is an error; so is a second CAMERA or BACK;
* on a light (EMITTANCE > 0) COLORMAP textures the emission (radiance = RGB x EMITTANCE x
  map, as COLORMAP multiplies RGB and a light emits RGB x EMITTANCE); with EMITMAP too it is
  an error, and NORMALMAP and ROUGHMAP are ignored with a warning (lights reflect nothing);
* only whole lines starting with ``//`` are comments;
* the bare-file-name fallback for missing paths applies to every path, not only to
  ones spelled ``../scenes/<file>``.
"""

from __future__ import annotations

import contextlib
import difflib
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchpt.config import MAX_SPP
from torchpt.environment import Environment
from torchpt.errors import SceneError, TorchptError
from torchpt.geometry.transforms import trs
from torchpt.io.imported import MeshImporter, problem_in
from torchpt.io.mesh import MeshData, load_mesh
from torchpt.input_guard import guarded, read_text, short, split_lines
from torchpt.io.paths import resolve_asset
from torchpt.limits import DEFAULT_LIMITS, Limits, over_limit
from torchpt.camera import Camera
from torchpt.scene import Scene
from torchpt.scene_builder import SceneBuilder
from torchpt.textures import load_texture

BLOCK_KEYWORDS = ("MATERIAL", "CAMERA", "OBJECT", "BACK")

# keyword -> number of numeric values
MATERIAL_KEYWORDS = {"RGB": 3, "SPECEX": 1, "SPECRGB": 3, "REFL": 1, "REFR": 1, "REFRIOR": 1, "EMITTANCE": 1}
# texture keyword -> key in scene.info["textures"][material_id]
TEXTURE_KEYWORDS = {"COLORMAP": "base_color", "NORMALMAP": "normal",
                    "ROUGHMAP": "roughness_metallic", "EMITMAP": "emission"}
CAMERA_KEYWORDS = {"RES": 2, "FOVY": 1, "ITERATIONS": 1, "DEPTH": 1, "FILE": 1, "EYE": 3, "LOOKAT": 3,
                   "UP": 3, "APERTURE": 1, "FOCALDIST": 1}
CAMERA_REQUIRED = ("RES", "FOVY", "ITERATIONS", "DEPTH", "FILE", "EYE", "LOOKAT", "UP")
SHAPES = ("cube", "sphere", "mesh")
OBJECT_KEYWORDS = {"material": 1, "TRANS": 3, "ROTAT": 3, "SCALE": 3}
# Optional in an OBJECT (torchpt's extension): a mesh keeps the materials of its file.
OBJECT_OPTIONAL = {"FILEMATERIALS": 0}
BACK_KEYWORDS = ("IMG",)

_ALL_KEYWORDS = (set(BLOCK_KEYWORDS) | set(MATERIAL_KEYWORDS) | set(TEXTURE_KEYWORDS) | set(CAMERA_KEYWORDS)
                 | set(SHAPES) | set(OBJECT_KEYWORDS) | set(OBJECT_OPTIONAL) | set(BACK_KEYWORDS))


_BLANKS = " \t\f\v"
_TOKEN_GAP = re.compile(r"[ \t\f\v]+")


@dataclass
class _Line:
    no: int          # 1-based line number
    tokens: list[str]
    rest: str        # the text after the first token, stripped (paths may hold spaces)

    @property
    def key(self) -> str:
        return self.tokens[0]

    @property
    def values(self) -> list[str]:
        return self.tokens[1:]


@dataclass
class _Block:
    header: _Line
    body: list[_Line] = field(default_factory=list)


def _plural(n: int, word: str = "value") -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


class _Parser:
    """Parses one file; every error goes through :meth:`error` so it names file and line."""

    def __init__(self, path: Path, text: str, limits: Limits = DEFAULT_LIMITS) -> None:
        self.path = path
        self.text = text
        self.limits = limits
        self.dir = path.parent
        self.label = str(path)

    def error(self, message: str, line: int | None = None) -> SceneError:
        return SceneError(message, self.label, line)

    # -- lexing ---------------------------------------------------------------------------
    def blocks(self) -> list[_Block]:
        blocks: list[_Block] = []
        current: _Block | None = None
        # Lines end at \n, \r\n or \r only, and tokens are separated by ASCII blanks only,
        # as an editor shows them (a form feed or U+2028 starts no line).
        for no, raw in enumerate(split_lines(self.text), start=1):
            s = raw.strip(_BLANKS)
            if not s:
                current = None  # a blank line ends the block
                continue
            if s.startswith("//"):
                continue
            tokens = _TOKEN_GAP.split(s)
            line = _Line(no, tokens, s[len(tokens[0]):].strip(_BLANKS))
            if tokens[0] in BLOCK_KEYWORDS:
                current = _Block(line)
                blocks.append(current)
            elif current is not None:
                current.body.append(line)
            elif tokens[0] in _ALL_KEYWORDS:
                raise self.error(f"{tokens[0]} outside a block (a block starts with MATERIAL <id>, CAMERA, "
                                 "OBJECT <id> or BACK <id>; a blank line ends a block)", no)
            else:
                raise self.error(f"unknown keyword {short(tokens[0])}{self._suggest(tokens[0], BLOCK_KEYWORDS)} "
                                 "(expected MATERIAL <id>, CAMERA, OBJECT <id> or BACK <id>)", no)
        return blocks

    @staticmethod
    def _suggest(word: str, known) -> str:
        known = list(known)
        for k in known:
            if k.lower() == word.lower():
                return f" (did you mean {k!r}?)"
        close = difflib.get_close_matches(word, known, n=1, cutoff=0.75)
        return f" (did you mean {close[0]!r}?)" if close else ""

    # -- values ---------------------------------------------------------------------------
    def count(self, line: _Line, n: int, what: str = "value") -> None:
        if len(line.values) != n:
            raise self.error(f"{line.key} expects {_plural(n, what)}, got {len(line.values)}", line.no)

    def floats(self, line: _Line, n: int) -> list[float]:
        self.count(line, n)
        out = []
        for tok in line.values:
            try:
                if "_" in tok:  # Python's float() accepts 1_000; the format does not
                    raise ValueError(tok)
                x = float(tok)
            except ValueError:
                raise self.error(f"{line.key}: {short(tok)} is not a number", line.no) from None
            if not math.isfinite(x):
                raise self.error(f"{line.key}: {short(tok)} is not a finite number", line.no)
            out.append(x)
        return out

    def ints(self, line: _Line, n: int) -> list[int]:
        self.count(line, n)
        out = []
        for tok in line.values:
            try:
                if "_" in tok:
                    raise ValueError(tok)
                if len(tok) > 20:  # past every count this format holds (and Python's 4300-digit limit)
                    raise self.error(f"{line.key}: an integer of {len(tok)} characters is too large", line.no)
                out.append(int(tok))
            except ValueError:
                raise self.error(f"{line.key}: {short(tok)} is not an integer", line.no) from None
        return out

    def path_value(self, line: _Line) -> str:
        if not line.rest:
            raise self.error(f"{line.key} expects a path, got nothing", line.no)
        return line.rest

    def find_file(self, line: _Line, raw: str, what: str) -> Path:
        found, tried = resolve_asset(raw, self.dir, bare_name_fallback=True)
        if found is None:
            raise self.error(f"{what} file not found: {raw!r} (tried {', '.join(str(t) for t in tried)})", line.no)
        return found

    def keyed(self, block: _Block, known: dict | tuple, where: str,
              extra: tuple[str, ...] = ()) -> dict[str, _Line]:
        """The block's lines by keyword; unknown and repeated keywords are errors.
        Lines whose keyword is in ``extra`` are left to the caller."""
        out: dict[str, _Line] = {}
        for line in block.body:
            if line.key in extra:
                continue
            if line.key not in known:
                hint = self._suggest(line.key, list(known) + list(extra))
                raise self.error(f"unknown keyword {short(line.key)} in {where}{hint}", line.no)
            if line.key in out:
                raise self.error(f"duplicate {line.key} in {where} (first on line {out[line.key].no})", line.no)
            out[line.key] = line
        return out

    def block_id(self, block: _Block, expected: int) -> int:
        h = block.header
        if len(h.values) != 1:
            raise self.error(f"{h.key} expects 1 value (its id), got {len(h.values)}", h.no)
        try:
            i = int(h.values[0])
        except ValueError:
            raise self.error(f"{h.key} id {h.values[0]!r} is not an integer", h.no) from None
        if i != expected:
            raise self.error(f"{h.key} id {i} out of order: expected {expected} "
                             "(ids count up from 0 in file order)", h.no)
        return i

    # -- blocks ---------------------------------------------------------------------------
    def material(self, block: _Block, mid: int) -> dict[str, Any]:
        where = f"MATERIAL {mid}"
        lines = self.keyed(block, {**MATERIAL_KEYWORDS, **TEXTURE_KEYWORDS}, where)
        missing = [k for k in MATERIAL_KEYWORDS if k not in lines]
        if missing:
            raise self.error(f"{where} lacks {', '.join(missing)} (all of {' '.join(MATERIAL_KEYWORDS)} "
                             "are required)", block.header.no)
        v = {k: self.floats(lines[k], n) for k, n in MATERIAL_KEYWORDS.items()}
        rgb, spec = v["RGB"], v["SPECRGB"]
        refl, refr, ior, emittance = v["REFL"][0], v["REFR"][0], v["REFRIOR"][0], v["EMITTANCE"][0]
        for k in ("RGB", "SPECRGB"):
            if any(x < 0 for x in v[k]):
                raise self.error(f"{k} values must be >= 0, got {' '.join(lines[k].values)}", lines[k].no)
        for k, p in (("REFL", refl), ("REFR", refr)):
            if not 0.0 <= p <= 1.0:
                raise self.error(f"{k} is a probability and must lie in [0, 1], got {p:g}", lines[k].no)
        if refl + refr > 1.0 + 1e-9:
            later = max(lines["REFL"].no, lines["REFR"].no)
            raise self.error(f"REFL + REFR must not exceed 1, got {refl:g} + {refr:g}", later)
        if emittance < 0:
            raise self.error(f"EMITTANCE must be >= 0, got {emittance:g}", lines["EMITTANCE"].no)

        def unit(k: str) -> None:
            if any(x > 1.0 for x in v[k]):
                raise self.error(f"{k} is a reflectance and must lie in [0, 1], got {' '.join(lines[k].values)}",
                                 lines[k].no)

        if emittance > 0:
            type_name, params = "emitter", {"emission": tuple(c * emittance for c in rgb)}
        else:
            if refl + refr < 1.0:
                unit("RGB")
            if refl > 0 or refr > 0:
                unit("SPECRGB")
            if refr > 0 and not ior > 0:
                raise self.error(f"REFRIOR must be > 0 when REFR > 0, got {ior:g}", lines["REFRIOR"].no)
            if refl == 1.0:
                type_name, params = "mirror", {"color": tuple(spec)}
            elif refr == 1.0:
                type_name, params = "dielectric", {"ior": ior, "color": tuple(spec)}
            elif refl == 0.0 and refr == 0.0:
                type_name, params = "diffuse", {"color": tuple(rgb)}
            else:
                type_name = "mixture"
                params = {"color": tuple(rgb), "specular_color": tuple(spec), "p_reflect": refl, "p_refract": refr}
                if refr > 0:
                    params["ior"] = ior
        textures = {}
        tex_lines = {}
        for k, slot in TEXTURE_KEYWORDS.items():
            if k in lines:
                textures[slot] = self.find_file(lines[k], self.path_value(lines[k]), f"{k} texture")
                tex_lines[slot] = lines[k].no
        emission = None
        if "emission" in textures:
            # EMITMAP: emitted radiance = texture colour x EMITTANCE (or x 1 when EMITTANCE is 0).
            if emittance > 0:
                params = {"emission": (emittance,) * 3}
            else:
                emission = (1.0, 1.0, 1.0)
        if "roughness_metallic" in textures and type_name == "diffuse":
            # A metallic-roughness map needs the pbr model; the map's G and B are the
            # roughness and metallic values (glTF factors of 1).
            type_name, params = "pbr", {"color": tuple(rgb), "roughness": 1.0, "metallic": 1.0}
        elif "roughness_metallic" in textures and type_name != "emitter":
            warnings.warn(f"{self.label}:{tex_lines['roughness_metallic']}: ROUGHMAP is ignored for a "
                          f"{type_name} material (REFL or REFR > 0); only diffuse materials become pbr",
                          stacklevel=2)
            textures.pop("roughness_metallic")
        if type_name == "emitter":
            if "base_color" in textures:
                # A light's RGB is the colour it emits; COLORMAP multiplies RGB, so on a light
                # it textures the emission: radiance = RGB x EMITTANCE x map.
                if "emission" in textures:
                    a, b = sorted((tex_lines["base_color"], tex_lines["emission"]))
                    raise self.error(f"{where}: COLORMAP and EMITMAP both set the light's emitted colour "
                                     f"(lines {a} and {b}); give one of them", b)
                textures["emission"] = textures.pop("base_color")
                tex_lines["emission"] = tex_lines.pop("base_color")
            for k, slot in (("NORMALMAP", "normal"), ("ROUGHMAP", "roughness_metallic")):
                if slot in textures:
                    warnings.warn(f"{self.label}:{tex_lines[slot]}: {k} is ignored for a light (EMITTANCE > 0): "
                                  "lights reflect nothing", stacklevel=2)
                    textures.pop(slot)
        return {"id": mid, "line": block.header.no, "type": type_name, "params": params, "textures": textures,
                "texture_lines": tex_lines, "emission": emission}

    def camera(self, block: _Block) -> tuple[Camera, int, int, str]:
        lines = self.keyed(block, CAMERA_KEYWORDS, "CAMERA")
        missing = [k for k in CAMERA_REQUIRED if k not in lines]
        if missing:
            raise self.error(f"CAMERA lacks {', '.join(missing)}", block.header.no)
        w, h = self.ints(lines["RES"], 2)
        if w <= 0 or h <= 0:
            raise self.error(f"RES values must be > 0, got {w} {h}", lines["RES"].no)
        if max(w, h) > self.limits.max_resolution:
            raise self.error(over_limit("RES: a side", max(w, h), self.limits.max_resolution, "max_resolution"),
                             lines["RES"].no)
        (fovy,) = self.floats(lines["FOVY"], 1)
        if not 0.0 < fovy < 90.0:
            raise self.error(f"FOVY must lie in (0, 90) degrees (the full vertical field of view is "
                             f"2*FOVY), got {fovy:g}", lines["FOVY"].no)
        (spp,) = self.ints(lines["ITERATIONS"], 1)
        if not 1 <= spp <= MAX_SPP:
            raise self.error(f"ITERATIONS must lie in [1, 2**32], got {spp}", lines["ITERATIONS"].no)
        (depth,) = self.ints(lines["DEPTH"], 1)
        if depth < 1:
            raise self.error(f"DEPTH must be >= 1, got {depth}", lines["DEPTH"].no)
        if depth > self.limits.max_depth:
            raise self.error(over_limit("DEPTH", depth, self.limits.max_depth, "max_depth"), lines["DEPTH"].no)
        self.count(lines["FILE"], 1)
        name = lines["FILE"].values[0]
        eye, lookat, up = (self.floats(lines[k], 3) for k in ("EYE", "LOOKAT", "UP"))
        aperture = 0.0
        if "APERTURE" in lines:
            (aperture,) = self.floats(lines["APERTURE"], 1)
            if aperture < 0:
                raise self.error(f"APERTURE must be >= 0, got {aperture:g}", lines["APERTURE"].no)
        focal = None
        if "FOCALDIST" in lines:
            (focal,) = self.floats(lines["FOCALDIST"], 1)
            if not focal > 0:
                raise self.error(f"FOCALDIST must be > 0, got {focal:g}", lines["FOCALDIST"].no)
        try:
            cam = Camera(eye=tuple(eye), lookat=tuple(lookat), up=tuple(up), fov_y=2.0 * fovy, width=w, height=h,
                         aperture=aperture, focal_distance=focal)
        except ValueError as e:
            msg = str(e)
            at = lines["UP"].no if " up " in f" {msg} " else (lines["LOOKAT"].no if "lookat" in msg else block.header.no)
            raise self.error(f"CAMERA: {msg}", at) from None
        return cam, spp, depth, name

    def object(self, block: _Block, oid: int) -> dict[str, Any]:
        where = f"OBJECT {oid}"
        shape_lines = [ln for ln in block.body if ln.key in SHAPES]
        if not shape_lines:
            known = list(OBJECT_KEYWORDS) + list(OBJECT_OPTIONAL)
            others = [ln for ln in block.body if ln.key not in known]
            if others and not self._suggest(others[0].key, known):
                # The line that is no OBJECT keyword is where the shape should be.
                ln = others[0]
                raise self.error(f"unknown shape {short(ln.key)} in {where}{self._suggest(ln.key, SHAPES)} "
                                 "(known shapes: cube, sphere, mesh <path>)", ln.no)
            if others:  # a misspelt keyword ('materal'): report it on its own line
                self.keyed(block, {**OBJECT_KEYWORDS, **OBJECT_OPTIONAL}, where)
            raise self.error(f"{where} lacks its shape line (cube, sphere or mesh <path>)", block.header.no)
        if len(shape_lines) > 1:
            a, b = shape_lines[:2]
            raise self.error(f"{where} has two shape lines ({a.key!r} on line {a.no}, {b.key!r} on line {b.no})",
                             b.no)
        shape = shape_lines[0]
        lines = self.keyed(block, {**OBJECT_KEYWORDS, **OBJECT_OPTIONAL}, where, extra=SHAPES)
        missing = [k for k in OBJECT_KEYWORDS if k not in lines]
        if missing:
            raise self.error(f"{where} lacks {', '.join(missing)}", block.header.no)
        rec: dict[str, Any] = {"id": oid, "line": block.header.no, "shape": shape.key, "shape_line": shape.no,
                               "lines": {k: ln.no for k, ln in lines.items()}}
        if shape.key == "mesh":
            raw = self.path_value(shape)
            rec["file"] = self.find_file(shape, raw, "mesh")
            rec["raw"] = raw
        elif shape.values:
            raise self.error(f"{shape.key} expects no values, got {len(shape.values)}", shape.no)
        rec["file_materials"] = "FILEMATERIALS" in lines
        if rec["file_materials"]:
            self.count(lines["FILEMATERIALS"], 0)
            if shape.key != "mesh":
                raise self.error(f"FILEMATERIALS is only for mesh objects, not {shape.key}",
                                 lines["FILEMATERIALS"].no)
        (rec["material"],) = self.ints(lines["material"], 1)
        rec["translate"] = self.floats(lines["TRANS"], 3)
        rec["rotate"] = self.floats(lines["ROTAT"], 3)
        rec["scale"] = self.floats(lines["SCALE"], 3)
        return rec

    def back(self, block: _Block) -> dict[str, Any]:
        lines = self.keyed(block, BACK_KEYWORDS, f"BACK {block.header.values[0]}")
        if "IMG" not in lines:
            raise self.error("BACK lacks IMG <path>", block.header.no)
        img = lines["IMG"]
        return {"image": self.find_file(img, self.path_value(img), "IMG background"), "line": img.no}

    # -- the whole file -------------------------------------------------------------------
    def parse(self) -> dict[str, Any]:
        blocks = self.blocks()
        if not blocks:
            raise self.error("the scene file is empty (no MATERIAL, CAMERA or OBJECT blocks)", 1)
        materials, objects = [], []
        camera = back = None
        camera_line = back_line = None
        for b in blocks:
            kind = b.header.key
            if kind == "MATERIAL":
                materials.append(self.material(b, self.block_id(b, len(materials))))
            elif kind == "OBJECT":
                objects.append(self.object(b, self.block_id(b, len(objects))))
            elif kind == "CAMERA":
                if camera_line is not None:
                    raise self.error(f"duplicate CAMERA block (first on line {camera_line})", b.header.no)
                if b.header.values:
                    raise self.error(f"CAMERA expects no values, got {len(b.header.values)}", b.header.no)
                camera_line = b.header.no
                camera = self.camera(b)
            else:  # BACK
                if back_line is not None:
                    raise self.error(f"only one BACK block is supported (first on line {back_line})", b.header.no)
                self.block_id(b, 0)
                back_line = b.header.no
                back = self.back(b)
        if camera is None:
            raise self.error("the scene has no CAMERA block")
        if not materials:
            raise self.error("the scene defines no MATERIAL")
        if not objects:
            raise self.error("the scene has no OBJECT")
        return {"materials": materials, "objects": objects, "camera": camera, "back": back}


_PACKAGE = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def _warnings_at(locate):
    """Warn again, once the block is done, the warnings torchpt raised in it as
    ``locate(message)`` (a message naming the scene file and line; None: unchanged).
    Other warnings pass through unchanged. On an error the warnings are dropped: the
    error is what the user needs."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    for w in caught:
        msg = str(w.message)
        try:
            ours = Path(w.filename).resolve().is_relative_to(_PACKAGE)
        except (OSError, ValueError):
            ours = False
        new = locate(msg) if ours else None
        warnings.warn(msg if new is None else new, w.category, stacklevel=4)


def _locate(label: str, located: dict[str, tuple[int, str]], name: str, msg: str) -> str:
    """``msg`` (about the object the builder calls ``name``) prefixed with the scene file,
    the object's line and the object, e.g. ``s.txt:30: OBJECT 0 (cube): dropped 4 ...``."""
    line, what = located[name]
    if msg.startswith(name + ": "):
        msg = msg[len(name) + 2:]
    return f"{label}:{line}: {what}: {msg}"


def _mesh_cached(cache: dict[Path, MeshData], path: Path, limits: Limits) -> MeshData:
    key = path.resolve()
    if key not in cache:
        cache[key] = load_mesh(path, limits)
    return cache[key]


def load_txt_scene(path: str | Path, limits: Limits | None = None) -> Scene:
    """Load a ``.txt`` scene. Raises :class:`SceneError` naming file and line on any problem.

    Textures (COLORMAP, NORMALMAP, ROUGHMAP, EMITMAP) are loaded into ``scene.textures``
    and the BACK image becomes ``scene.background`` (a lat-long
    :class:`~torchpt.environment.Environment`); their paths are also recorded in
    ``scene.info['textures']`` (``{material_id: {slot: Path}}``, slots ``base_color``,
    ``normal``, ``roughness_metallic``, ``emission``) and ``scene.info['background']``
    (``{'image': Path}`` or ``None``). A diffuse material with a ROUGHMAP becomes
    ``pbr`` (see ``docs/materials.md``); every other material keeps its mapping.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError("scene file not found", path)
    with guarded(path, SceneError):
        return _load(path, limits or DEFAULT_LIMITS)


def _load(path: Path, limits: Limits) -> Scene:
    text = read_text(path, SceneError)
    p = _Parser(path, text, limits)
    rec = p.parse()
    camera, spp, depth, name = rec["camera"]

    builder = SceneBuilder(name=name, source=str(path), limits=limits)
    builder.camera, builder.spp, builder.max_depth = camera, spp, depth
    for m in rec["materials"]:
        try:
            mid = builder.add_material(m["type"], name=f"material{m['id']}", **m["params"])
            if m["emission"] is not None:
                builder.set_emission(mid, m["emission"])
        except ValueError as e:  # the parser's checks should have caught it; keep the line anyway
            raise p.error(f"MATERIAL {m['id']}: {e}", m["line"]) from None
        for slot, tpath in m["textures"].items():
            try:
                builder.set_texture(mid, slot, tpath)
            except TorchptError as e:
                raise p.error(f"MATERIAL {m['id']}: cannot use texture {tpath.name!r}: {e}",
                              m["texture_lines"][slot]) from None
    n_mat = len(rec["materials"])
    meshes: dict[Path, MeshData] = {}
    importer = MeshImporter(builder)
    located: dict[str, tuple[int, str]] = {}  # builder name of an object -> (its line, how to name it)
    for o in rec["objects"]:
        where = f"OBJECT {o['id']}"
        if not 0 <= o["material"] < n_mat:
            raise p.error(f"{where}: material {o['material']} is not defined (the file defines materials "
                          f"0..{n_mat - 1})", o["lines"]["material"])
        m = trs(o["translate"], o["rotate"], o["scale"])
        mesh_object = o["shape"] == "mesh"
        name = f"object{o['id']}:{o['file'].name if mesh_object else o['shape']}"
        located[name] = (o["line"], f"{where} (mesh {o['raw']!r})" if mesh_object else f"{where} ({o['shape']})")
        try:
            if o["shape"] == "sphere":
                builder.add_sphere(m, o["material"])
            elif o["shape"] == "cube":
                dropped = builder.dropped_triangles
                with _warnings_at(lambda msg: _locate(p.label, located, name, msg)):
                    builder.add_cube(m, o["material"], name=name)
                    if builder.dropped_triangles - dropped == 12:  # (then its warning is not needed)
                        raise ValueError("cube transform is singular: all 12 triangles have no area (a scale "
                                         "near zero, or a size far below its distance from the origin?)")
            else:
                try:
                    with _warnings_at(lambda msg: f"{p.label}:{o['shape_line']}: {where}: {msg}"):
                        mesh = _mesh_cached(meshes, o["file"], limits)
                except SceneError as e:
                    raise p.error(f"{where}: cannot use mesh {o['raw']!r}: {problem_in(e, o['file'])}",
                                  o["shape_line"]) from None
                try:
                    with _warnings_at(lambda msg: _locate(p.label, located, name, msg)):
                        importer.add(mesh, m, o["material"], name, file_materials=o["file_materials"])
                except SceneError as e:
                    raise p.error(f"{where}: cannot use the materials of {o['raw']!r}: {problem_in(e, o['file'])}",
                                  o["lines"].get("FILEMATERIALS", o["shape_line"])) from None
        except ValueError as e:
            at = o["lines"]["SCALE"] if "singular" in str(e) else o["line"]
            raise p.error(f"{where}: {e}", at) from None
    if rec["back"] is not None:
        try:
            image, _ = load_texture(rec["back"]["image"], srgb=True, limits=limits)
            builder.background = Environment.from_image(image, source=str(rec["back"]["image"]))
        except TorchptError as e:
            raise p.error(f"BACK 0: cannot use image {rec['back']['image'].name!r}: {e}", rec["back"]["line"]) from None
    try:
        # Meshes become triangles here: their warnings name the object they come from.
        with _warnings_at(lambda msg: next((_locate(p.label, located, n, msg) for n in located
                                            if msg.startswith(n + ": ")), None)):
            scene = builder.build()
    except ValueError as e:
        raise p.error(str(e)) from None

    textures = {m["id"]: m["textures"] for m in rec["materials"] if m["textures"]}
    textures.update(importer.textures)
    scene.info["textures"] = textures
    scene.info["background"] = None if rec["back"] is None else {"image": rec["back"]["image"]}
    return scene
