"""Material types by name, with their documented parameters.

Every material in a scene is one row of a :class:`~torchpt.materials.table.MaterialTable`.
A type declares which user-facing parameters it takes and which table column each
fills; everything else keeps the column default. Loaders call
:func:`material_row` and turn its ``ValueError`` into a ``SceneError`` naming the
file and line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

# Columns of the material table and their defaults. Colours are linear RGB.
COLUMNS: dict[str, Any] = {
    "base_color": (0.8, 0.8, 0.8),
    "specular_color": (1.0, 1.0, 1.0),
    "emission": (0.0, 0.0, 0.0),
    "ior": 1.5,
    "p_reflect": 0.0,
    "p_refract": 0.0,
    "schlick": 0.0,  # 1.0: Schlick's Fresnel approximation, 0.0: exact unpolarised Fresnel
    "roughness": 0.5,
    "metallic": 0.0,
}

#: Integer columns: texture ids into the scene's TextureSet (-1 = no texture). The
#: slot names are those of ``scene.info['textures']`` and the YAML ``textures:`` key.
TEXTURE_COLUMNS: dict[str, str] = {
    "base_color": "tex_base_color",
    "normal": "tex_normal",
    "roughness_metallic": "tex_roughness_metallic",
    "emission": "tex_emission",
}


def _shown(v: Any) -> str:
    """``repr(v)`` cut short: a value from a file may be any length."""
    text = repr(v)
    return text if len(text) <= 60 else text[:60] + "..."


@dataclass(frozen=True)
class Param:
    column: str
    doc: str
    check: Callable[[Any], Any]


#: The material table is float32: a larger value would become inf when the scene is built.
FLOAT32_MAX = 3.4028234663852886e38


def _color(v: Any) -> tuple[float, float, float]:
    if isinstance(v, (int, float)):
        v = (v, v, v)
    try:
        vals = tuple(float(x) for x in v)
    except OverflowError:  # an integer past every float (YAML reads 1 and 400 zeros as one)
        raise ValueError(f"colour values must fit in float32 (at most {FLOAT32_MAX:.4g}), got an integer "
                         "beyond the float range") from None
    except (TypeError, ValueError):
        raise ValueError(f"expected an RGB triple of numbers, got {_shown(v)}") from None
    if len(vals) != 3:
        raise ValueError(f"expected 3 values (r g b), got {len(vals)}")
    if any(x != x or x < 0 or x == float("inf") for x in vals):
        raise ValueError(f"colour values must be finite and >= 0, got {vals}")
    if any(x > FLOAT32_MAX for x in vals):
        raise ValueError(f"colour values must fit in float32 (at most {FLOAT32_MAX:.4g}), got {vals}")
    return vals


#: Emitted radiance above this is an error. The film sums every sample and its square (for
#: the per-pixel variance) in float32: at 1e15 a pixel's sum of squares stays finite over
#: ~3e8 samples of path weight 1, and its sum over all 2**32. No physical scene comes near
#: it: the sun's disc is about 2e7 W/(sr m^2). (At 3e38, inside float32, two samples
#: already summed to an inf pixel.)
MAX_RADIANCE = 1e15


def too_bright(what: str) -> str:
    """The message for ``what`` (a value and where it came from) past MAX_RADIANCE."""
    return f"{what}; emitted radiance must be at most {MAX_RADIANCE:g} (the film squares each sample in float32)"


def parse_radiance(v: Any) -> tuple[float, float, float]:
    vals = _color(v)
    if any(x > MAX_RADIANCE for x in vals):
        raise ValueError(too_bright(f"got {vals}"))
    return vals


def _unit_color(v: Any) -> tuple[float, float, float]:
    vals = _color(v)
    if any(x > 1.0 for x in vals):
        raise ValueError(f"reflectance values must lie in [0, 1], got {vals}")
    return vals


def _number(v: Any) -> float:
    try:
        return float(v)
    except OverflowError:
        raise ValueError("expected a number within the float range, got an integer beyond it") from None
    except (TypeError, ValueError):
        raise ValueError(f"expected a number, got {_shown(v)}") from None


def _probability(v: Any) -> float:
    x = _number(v)
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"expected a probability in [0, 1], got {x}")
    return x


def _ior(v: Any) -> float:
    x = _number(v)
    # > 0 after rounding to the table's float32 (1e-50 would become 0)
    if not (x <= FLOAT32_MAX and x * 2.0**149 >= 0.5):
        raise ValueError(f"index of refraction must be finite and > 0 (and fit in float32), got {x}")
    return x


def _fresnel(v: Any) -> float:
    if v in ("exact", "schlick"):
        return 1.0 if v == "schlick" else 0.0
    raise ValueError(f"fresnel must be 'exact' or 'schlick', got {v!r}")


@dataclass(frozen=True)
class MaterialType:
    name: str
    kind: int  # row value of MaterialTable.kind; the integrator dispatches on it
    doc: str
    params: dict[str, Param] = field(default_factory=dict)
    delta: bool = False  # every lobe is a Dirac delta (no light sampling possible)


MATERIAL_TYPES: dict[str, MaterialType] = {}


def register(mt: MaterialType) -> MaterialType:
    MATERIAL_TYPES[mt.name] = mt
    return mt


EMITTER = register(MaterialType(
    "emitter", 0, "A light: emits `emission` (linear RGB radiance) on both sides and reflects nothing.",
    {"emission": Param("emission", "emitted radiance, linear RGB", parse_radiance)}))
DIFFUSE = register(MaterialType(
    "diffuse", 1, "Lambertian reflector, two-sided.",
    {"color": Param("base_color", "albedo, linear RGB in [0, 1]", _unit_color)}))
MIRROR = register(MaterialType(
    "mirror", 2, "Perfect specular reflector, tinted by `color`.",
    {"color": Param("specular_color", "tint, linear RGB in [0, 1]", _unit_color)}, delta=True))
DIELECTRIC = register(MaterialType(
    "dielectric", 3, "Smooth glass: Snell refraction and Fresnel reflection, tinted by `color`.",
    {"ior": Param("ior", "index of refraction of the inside (outside is 1)", _ior),
     "color": Param("specular_color", "tint of reflection and refraction, RGB in [0, 1]", _unit_color),
     "fresnel": Param("schlick", "'exact' (default) or 'schlick'", _fresnel)}, delta=True))
MIXTURE = register(MaterialType(
    "mixture", 4,
    "The .txt format's probabilistic mix: mirror with probability p_reflect (tinted by "
    "specular_color), dielectric with probability p_refract, diffuse (color) otherwise.",
    {"color": Param("base_color", "diffuse albedo, RGB in [0, 1]", _unit_color),
     "specular_color": Param("specular_color", "mirror/glass tint, RGB in [0, 1]", _unit_color),
     "p_reflect": Param("p_reflect", "probability of a mirror event", _probability),
     "p_refract": Param("p_refract", "probability of a dielectric event", _probability),
     "ior": Param("ior", "index of refraction of the inside", _ior),
     "fresnel": Param("schlick", "'exact' (default) or 'schlick'", _fresnel)}))

PBR = register(MaterialType(
    "pbr", 5,
    "The glTF 2.0 metallic-roughness model: GGX specular (alpha = roughness^2, Smith "
    "masking-shadowing, visible-normal sampling) with F0 = 0.04 for the dielectric part "
    "and F0 = color for metals, plus an energy-preserving diffuse lobe for the "
    "dielectric part; optionally emissive. Every parameter can be textured.",
    {"color": Param("base_color", "base colour, linear RGB in [0, 1]", _unit_color),
     "metallic": Param("metallic", "metalness in [0, 1] (default 0)", _probability),
     "roughness": Param("roughness", "perceptual roughness in [0, 1] (default 0.5); alpha = roughness^2",
                        _probability),
     "emission": Param("emission", "emitted radiance, linear RGB (default 0)", parse_radiance)}))

ROUGH_DIELECTRIC = register(MaterialType(
    "rough_dielectric", 6,
    "Rough glass: GGX microfacet reflection and refraction (Walter et al. 2007), "
    "visible-normal sampling, exact Fresnel, tinted by `color`.",
    {"ior": Param("ior", "index of refraction of the inside (outside is 1)", _ior),
     "roughness": Param("roughness", "perceptual roughness in [0, 1] (default 0.5); alpha = roughness^2",
                        _probability),
     "color": Param("specular_color", "tint of reflection and refraction, RGB in [0, 1]", _unit_color)}))

KIND_NAMES = {mt.kind: mt.name for mt in MATERIAL_TYPES.values()}


def material_row(type_name: str, params: dict[str, Any]) -> dict[str, Any]:
    """Validate a material description and return its full table row.

    Raises ``ValueError`` naming the offending key; the caller adds file and line.
    """
    if type_name not in MATERIAL_TYPES:
        raise ValueError(f"unknown material type {type_name!r}; known: {', '.join(sorted(MATERIAL_TYPES))}")
    mt = MATERIAL_TYPES[type_name]
    row = dict(COLUMNS)
    row.update({col: -1 for col in TEXTURE_COLUMNS.values()})
    row["kind"] = mt.kind
    for key, value in params.items():
        if key not in mt.params:
            raise ValueError(f"unknown parameter {key!r} for material type {type_name!r}; "
                             f"known: {', '.join(sorted(mt.params)) or 'none'}")
        try:
            row[mt.params[key].column] = mt.params[key].check(value)
        except ValueError as e:
            raise ValueError(f"{key}: {e}") from None
    if type_name == "mixture" and row["p_reflect"] + row["p_refract"] > 1.0 + 1e-6:
        raise ValueError(f"p_reflect + p_refract must not exceed 1, got "
                         f"{row['p_reflect']} + {row['p_refract']}")
    return row
