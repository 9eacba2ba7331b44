"""Wavefront MTL material libraries -> :class:`~torchpt.io.imported.ImportedMaterial`.

trimesh reads an OBJ's geometry and groups its faces by ``usemtl`` name, but its MTL
reader keeps only Kd/Ka/Ks/Ns typed, silently drops a ``map_Kd`` whose file is
missing or that carries options (``-s 2 2 file.png``), and needs Pillow to keep any
texture. So torchpt reads the libraries itself (every ``mtllib``, not only the first)
and gives trimesh only the material names (see :mod:`torchpt.io.mesh`).

The mapping onto the registry, first match wins (also in ``docs/scenes.md``):

======================================  ==============================================
``Ke`` > 0 or ``map_Ke``                ``emitter``: emission = Ke (× map_Ke)
``illum`` 4, 6, 7, 9, or d < 1 with Ni  ``dielectric`` (ior = Ni, tint = Tf); ``rough_dielectric`` if Ns < 1000
``illum`` 3, 5, 8 and Kd black          ``mirror`` (tint = Ks); metallic ``pbr`` (color = Ks) if Ns < 1000
``illum`` 3, 5, 8 and Kd not black      ``pbr`` (color = Kd, metallic 0): Fresnel reflection instead of Ks
``Pr`` or ``Pm`` (PBR extension)        ``pbr``: color = Kd, roughness = Pr, metallic = Pm
Ks > 0 and illum ≥ 2 (or no illum)      ``pbr``: color = Kd, metallic 0, roughness from Ns
otherwise                               ``diffuse``: color = Kd
======================================  ==============================================

Roughness from the Phong exponent: Walter et al. 2007 match Phong's exponent to a
Beckmann (≈ GGX) width by alpha = sqrt(2 / (Ns + 2)); torchpt's roughness is
perceptual (alpha = roughness²), so roughness = (2 / (Ns + 2)) ** 0.25.

Textures: ``map_Kd`` -> base colour; ``norm`` / ``map_Kn`` -> tangent-space normal map;
``map_bump`` / ``bump`` (a height map) -> converted to a normal map with ``-bm`` as
scale (:func:`torchpt.textures.height_to_normal`); ``map_Ke`` -> emission. ``-clamp on``
selects clamped lookups. Anything else that changes the look is ignored with a note.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from torchpt.errors import SceneError
from torchpt.input_guard import guarded, split_lines
from torchpt.io.imported import ImportedMaterial, TextureRef, clamp_unit

_COLOR_KEYS = ("kd", "ks", "ka", "ke", "tf")
_SCALAR_KEYS = ("ns", "ni", "d", "tr", "illum", "pr", "pm", "ps", "pc", "pcr", "aniso", "anisor",
                "sharpness")
# Texture statements: the ones used, then the ones ignored with a note. (The ambient
# map, map_Ka, is parsed and ignored silently: a path tracer computes ambient light.)
_USED_MAPS = ("map_kd", "map_ke", "norm", "map_kn", "map_bump", "bump")
_IGNORED_MAPS = ("map_ks", "map_ns", "map_d", "map_pr", "map_pm", "map_ps", "disp", "decal", "refl")
# Options of texture statements -> how many values they take (at most, for -o -s -t).
_OPTIONS = {"-blendu": 1, "-blendv": 1, "-boost": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1,
            "-clamp": 1, "-bm": 1, "-imfchan": 1, "-type": 1, "-cc": 1}
_CHANNELS = {"r": 0, "g": 1, "b": 2, "m": None, "l": None}
#: How messages spell the statements (the file's own spelling is not repeated).
_KEY_NAMES = {k: k.capitalize() for k in _COLOR_KEYS + _SCALAR_KEYS} | {
    k: k[:4] + k[4:].capitalize() if k.startswith("map_") else k for k in _USED_MAPS + _IGNORED_MAPS + ("map_ka",)}
_GLASS_ILLUM = (4, 6, 7, 9)
_MIRROR_ILLUM = (3, 5, 8)
#: The top of the usual Ns range; mirrors and glass at or above it stay perfectly smooth.
SMOOTH_NS = 1000.0


def roughness_from_ns(ns: float) -> float:
    """Perceptual roughness for a Phong exponent: (2 / (Ns + 2)) ** 0.25, in [0, 1]."""
    return min(1.0, (2.0 / (max(ns, 0.0) + 2.0)) ** 0.25)


# An MTL file is one the scene merely names (``mtllib /etc/passwd`` is possible): no message
# quotes its content. Errors and notes give the statement's keyword (one torchpt knows)
# and the line, never the values or the unknown words.


def _number(tok: str, key: str, path: Path, line: int) -> float:
    try:
        x = float(tok)
    except ValueError:
        raise SceneError(f"{key}: expected a number", path, line) from None
    if not math.isfinite(x):
        raise SceneError(f"{key}: expected a finite number", path, line)
    return x


def _texture_statement(tokens: list[str], key: str, path: Path, line: int) -> tuple[str, dict[str, list[str]]]:
    """(file name, {option: values}) of ``map_Kd -s 2 2 file name.png``."""
    options: dict[str, list[str]] = {}
    i = 0
    while i < len(tokens) and tokens[i].lower() in _OPTIONS:
        opt, n = tokens[i].lower(), _OPTIONS[tokens[i].lower()]
        vals = []
        i += 1
        while len(vals) < n and i < len(tokens) - 1:  # the last token is always the file
            if opt in ("-o", "-s", "-t") and vals:
                try:
                    float(tokens[i])
                except ValueError:
                    break
            vals.append(tokens[i])
            i += 1
        options[opt] = vals
    if i >= len(tokens):
        raise SceneError(f"{key}: no file name", path, line)
    return " ".join(tokens[i:]), options


def parse_mtl(path: Path) -> dict[str, dict[str, Any]]:
    """The raw statements of one MTL file: ``{material name: {key: value}}`` (keys lower case).

    Colours become 3-tuples, scalars floats, texture statements
    ``(file name, options, line)``; anything else is kept as its tokens so it can be
    reported. Raises :class:`SceneError` (file and line) on a malformed number.
    """
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise SceneError(f"cannot read material library: {e.strerror}", path) from None
    with guarded(path, SceneError, "cannot read material library"):
        return _parse(path, text)


def _parse(path: Path, text: str) -> dict[str, dict[str, Any]]:
    materials: dict[str, dict[str, Any]] = {}
    current: dict[str, Any] | None = None
    for no, raw in enumerate(split_lines(text), start=1):
        tokens = raw.strip().split()
        if not tokens or tokens[0].startswith("#"):
            continue
        key = tokens[0].lower()
        values = tokens[1:]
        if key == "newmtl":
            if not values:
                raise SceneError("newmtl without a name", path, no)
            current = {}
            materials[" ".join(values)] = current
            continue
        if current is None:
            raise SceneError("expected 'newmtl <name>' before any other statement (is this a material "
                             "library?)", path, no)
        if key in _COLOR_KEYS:
            if values and values[0].lower() in ("spectral", "xyz"):
                current.setdefault("_unsupported", []).append(f"{_KEY_NAMES.get(key, key)} {values[0].lower()}")
                continue
            if len(values) not in (1, 3):
                raise SceneError(f"{_KEY_NAMES.get(key, key)} expects 1 or 3 values, got {len(values)}", path, no)
            rgb = tuple(_number(t, _KEY_NAMES.get(key, key), path, no) for t in values)
            current[key] = rgb * 3 if len(rgb) == 1 else rgb
        elif key in _SCALAR_KEYS:
            if key == "d" and values and values[0].lower() == "-halo":
                current.setdefault("_unsupported", []).append("d -halo")
                values = values[1:]
            if len(values) != 1:
                raise SceneError(f"{_KEY_NAMES.get(key, key)} expects 1 value, got {len(values)}", path, no)
            current[key] = _number(values[0], _KEY_NAMES.get(key, key), path, no)
        elif key in _USED_MAPS or key in _IGNORED_MAPS or key == "map_ka":
            name, options = _texture_statement(values, _KEY_NAMES.get(key, key), path, no)
            current[key] = (name, options, no)
        else:
            current.setdefault("_unknown", []).append(no)
    return materials


def _texture(path: Path, name: str, options: dict[str, list[str]], notes: list[str], what: str,
             bump: bool = False) -> TextureRef:
    """A texture next to the MTL file; its options that torchpt cannot honour become notes."""
    # Files written on Windows use backslashes; a bare name next to the MTL is tried too.
    rel = Path(name.replace("\\", "/"))
    p = rel if rel.is_absolute() else path.parent / rel
    if not p.is_file() and (path.parent / rel.name).is_file():
        p = path.parent / rel.name
    mode = "clamp" if options.get("-clamp", ["off"])[:1] == ["on"] else "wrap"
    for opt, default in (("-o", 0.0), ("-s", 1.0), ("-t", 0.0)):
        if opt in options and any(float(v) != default for v in options[opt] if _is_number(v)):
            notes.append(f"{what} {opt} {' '.join(f'{float(v):g}' for v in options[opt] if _is_number(v))} "
                         "ignored (no UV transform)")
    if "-mm" in options or options.get("-cc", ["off"])[:1] == ["on"]:
        notes.append(f"{what} -mm/-cc ignored")
    scale = channel = None
    if bump:
        scale = float(options["-bm"][0]) if options.get("-bm") and _is_number(options["-bm"][0]) else 1.0
        chan = (options.get("-imfchan") or ["l"])[0].lower()
        if chan not in _CHANNELS:
            notes.append(f"{what} -imfchan: unsupported channel, the mean of R, G, B is the height")
        channel = _CHANNELS.get(chan)
    return TextureRef(label=str(p), path=p, mode=mode, height_scale=scale, channel=channel)


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def map_material(name: str, raw: dict[str, Any], path: Path) -> ImportedMaterial:
    """Map one material's raw statements (from :func:`parse_mtl`) onto a registry type."""
    notes: list[str] = []
    has = lambda k: k in raw  # noqa: E731
    kd_given = has("kd")
    kd = clamp_unit(raw.get("kd", (0.8, 0.8, 0.8)), "Kd", notes)
    ks = clamp_unit(raw["ks"], "Ks", notes) if has("ks") else None
    ke = tuple(max(0.0, x) for x in raw["ke"]) if has("ke") else None
    ns = raw.get("ns")
    d = raw.get("d", 1.0 - raw["tr"] if has("tr") else None)
    illum = int(raw.get("illum", 2))
    smooth = ns is None or ns >= SMOOTH_NS
    textures: dict[str, TextureRef] = {}

    def tex(key: str, what: str, bump: bool = False) -> TextureRef:
        file_name, options, _ = raw[key]
        return _texture(path, file_name, options, notes, what, bump)

    if (ke is not None and max(ke) > 0) or has("map_ke"):
        type_name, params = "emitter", {"emission": ke if ke is not None and max(ke) > 0 else (1.0, 1.0, 1.0)}
        if has("map_ke"):
            textures["emission"] = tex("map_ke", "map_Ke")
        if kd_given and max(kd) > 0:
            notes.append("Kd dropped: an emitter reflects nothing")
    elif illum in _GLASS_ILLUM or (d is not None and d < 1 and has("ni")):
        ior = raw.get("ni")
        if ior is None or not ior > 0:
            notes.append("no Ni: ior 1.5" if ior is None else f"Ni {ior:g} unusable: ior 1.5")
            ior = 1.5
        color = clamp_unit(raw["tf"], "Tf", notes) if has("tf") else (1.0, 1.0, 1.0)
        if smooth:
            type_name, params = "dielectric", {"ior": ior, "color": color}
        else:
            type_name, params = "rough_dielectric", {"ior": ior, "color": color,
                                                     "roughness": roughness_from_ns(ns)}
        if d is not None and 0 < d < 1:
            notes.append(f"d {d:g}: the glass is fully transparent (no partial opacity)")
    elif illum in _MIRROR_ILLUM:
        spec = ks if ks is not None else (1.0, 1.0, 1.0)
        if kd_given and max(kd) > 0:
            type_name, params = "pbr", {"color": kd, "metallic": 0.0,
                                        "roughness": 0.0 if ns is None else roughness_from_ns(ns)}
            notes.append(f"illum {illum} (diffuse plus reflection): the reflection is the pbr "
                         "dielectric's Fresnel reflection, Ks is ignored")
        elif smooth:
            type_name, params = "mirror", {"color": spec}
        else:
            type_name, params = "pbr", {"color": spec, "metallic": 1.0, "roughness": roughness_from_ns(ns)}
    elif has("pr") or has("pm"):
        type_name, params = "pbr", {"color": kd, "roughness": min(max(raw.get("pr", 0.5), 0.0), 1.0),
                                    "metallic": min(max(raw.get("pm", 0.0), 0.0), 1.0)}
    elif ks is not None and max(ks) > 0 and illum >= 2:
        type_name, params = "pbr", {"color": kd, "metallic": 0.0,
                                    "roughness": 0.5 if ns is None else roughness_from_ns(ns)}
    else:
        type_name, params = "diffuse", {"color": kd}

    if type_name != "emitter":
        if has("map_kd"):
            if type_name in ("diffuse", "pbr"):
                textures["base_color"] = tex("map_kd", "map_Kd")
            else:
                notes.append(f"map_Kd ignored: a {type_name} has no base colour")
        normal_key = next((k for k in ("norm", "map_kn") if has(k)), None)
        bump_key = next((k for k in ("map_bump", "bump") if has(k)), None)
        if normal_key is not None:
            textures["normal"] = tex(normal_key, normal_key)
            if bump_key is not None:
                notes.append(f"{bump_key} ignored: the material has a normal map ({normal_key})")
        elif bump_key is not None:
            textures["normal"] = tex(bump_key, bump_key, bump=True)
            notes.append(f"{bump_key} (a height map) converted to a normal map with per-texel slopes "
                         f"x {textures['normal'].height_scale:g}")
        if d is not None and d < 1 and type_name not in ("dielectric", "rough_dielectric"):
            notes.append(f"d {d:g} (alpha transparency) is not supported: rendered opaque")
    else:
        dropped = [k for k in ("map_kd", "norm", "map_kn", "map_bump", "bump") if has(k)]
        if dropped:
            notes.append(f"{', '.join(dropped)} ignored on an emitter")
    for k in _IGNORED_MAPS:
        if has(k):
            notes.append(f"{k} ignored")
    for k in ("ps", "pc", "pcr", "aniso", "anisor"):
        if raw.get(k, 0.0) != 0.0:
            notes.append(f"{k} {raw[k]:g} ignored (no sheen, clearcoat or anisotropy)")
    if raw.get("_unsupported"):
        notes.append("ignored: " + ", ".join(raw["_unsupported"]))
    unknown = raw.get("_unknown", [])
    if unknown:
        shown = ", ".join(map(str, unknown[:8])) + (", ..." if len(unknown) > 8 else "")
        notes.append(f"{len(unknown)} statement(s) torchpt does not know ignored ({path.name} line(s) {shown})")
    return ImportedMaterial(name=name, type=type_name, params=params, textures=textures, notes=tuple(notes))


def read_libraries(paths: list[Path]) -> tuple[dict[str, ImportedMaterial], list[str]]:
    """Every material of the MTL files ``paths`` (later definitions of a name win), and the
    problems that make the libraries unusable (missing files)."""
    materials: dict[str, ImportedMaterial] = {}
    errors: list[str] = []
    for p in paths:
        if not p.is_file():
            errors.append(f"material library not found: {p}")
            continue
        try:  # a bad library matters only to a scene that uses the file's materials
            for name, raw in parse_mtl(p).items():
                materials[name] = map_material(name, raw, p)
        except SceneError as e:
            errors.append(str(e))
    return materials, errors


#: Faces that use no MTL material get this when the scene gives no material either.
DEFAULT_MATERIAL = ImportedMaterial(name="default", type="diffuse", params={"color": (0.8, 0.8, 0.8)})
