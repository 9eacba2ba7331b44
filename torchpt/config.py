"""Settings dataclasses with documented defaults; YAML maps onto them one to one.

Unknown keys are errors naming the key (and file). Command-line overrides use the
``key=value`` form (``--set render.compact=false``) or the named flags.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from torchpt.errors import ConfigError
from torchpt.input_guard import BoundedSafeLoader, guarded, load_yaml, read_text
from torchpt.limits import Limits, over_limit
from torchpt.options import ACCELERATORS, TracerOptions


@dataclass
class RenderSettings:
    """How to render; every field has a default.

    spp: samples per pixel (None: the scene's ITERATIONS / render.spp).
    max_depth: ray segments per path counted from the camera (None: the scene's DEPTH).
    seed: the random streams are keyed by (seed, sample, pixel).
    integrator: 'nee' (next-event estimation with MIS, the default) or 'naive' (paths
        gather light only when they hit it, as in the original tracer).
    sort_materials: group rays by material type with a sort (False: boolean masks).
    compact: drop dead paths after each bounce (False: keep tracing them, for measurement).
    russian_roulette / rr_depth: unbiased path termination from segment ``rr_depth`` on.
    antialias: jitter primary rays inside the pixel (False: pixel centres).
    first_hit_cache: with ``antialias`` off and a pinhole camera, every sample of a
        pixel starts with the same ray: trace its first hit once per pixel and reuse it
        for every sample (the same image, faster; ignored with anti-aliasing, a thin
        lens, or geometry that needs gradients).
    sampler: 'independent' (every dimension hashed) or 'sobol' (the camera's and the
        first vertex's 2D choices stratified over each pixel's samples by a scrambled
        Sobol sequence; the rest hashed). Both are unbiased.
    batch_spp: samples per pixel per batch (None: from ``memory_budget_mb``).
    memory_budget_mb: bounds a batch's working set (about 1 KiB per path in flight);
        None: 1024 on the CPU, a quarter of the GPU's memory (at most 32768) on CUDA.
    accel: ray-query accelerator: 'auto' | 'brute' | 'torch' | 'embree' | 'triton'.
        'brute' tests every triangle (reference); 'torch' is the binned-SAH BVH with torch
        traversal (any device); 'embree' is Embree 4 (CPU only; the library the embreex wheel ships);
        'triton' is the BVH with a Triton traversal kernel (CUDA). 'auto': brute force
        below 64 triangles, else triton on CUDA if triton imports, embree on CPU where
        it runs (libembree4 found, a C compiler for its queries), else torch. See docs/accel.md.
    dtype: 'float32' or 'float64' tracing; None (the default): the scene's own, so a
        scene made float64 (``scene.to(device, torch.float64)``) renders in float64 and
        every other one (scene files load as float32) in float32. See :meth:`tracing_dtype`.
    compile: torch.compile the per-ray shading arithmetic (BSDF sampling, light
        sampling, MIS weights; one graph per material type, one for emitter hits) into
        fused kernels, and the ray queries' elementwise parts: the sphere test, the torch
        BVH's slab test, for scenes of at most 64 triangles a dense brute-force test
        (every ray against every triangle, no host syncs), and the surface evaluation at
        hits (positions, normals, uvs). On a CPU only the dense test is compiled: the
        sphere and slab tests ran slower compiled there, and compiled surfaces gained
        nothing measurable in a render (torchpt.compiling.compiles_ray_query). The
        first batch pays the compile (seconds on the CPU); if compiling fails the render
        goes on eagerly with a warning. Off by default.
    gradients: how a render whose scene has tensors requiring grad is differentiated.
        'replay' (the default): the forward renders with no graph and the backward
        traces each batch again, so memory is bounded by one batch whatever the spp
        (torchpt.gradients); 'autograd': plain autograd records every bounce of every
        sample (the reference the replay is tested against). Both give the same
        gradients to float rounding.
    limits: resource bounds on what the scene may ask for (path depth, resolution,
        texture size, triangles, YAML nesting and size), a :class:`~torchpt.limits.Limits`;
        ``limits: {max_depth: 4096}`` raises one. Listed in docs/ACCURACY.md §5.
    tracer: how the work is scheduled where that leaves the result alone (shadow-ray
        masks, torch.compile's dynamic shapes, the BVH width, the Triton launch shape):
        :class:`~torchpt.options.TracerOptions`, e.g. ``--set render.tracer.bvh_width=4``.
    """

    spp: int | None = None
    max_depth: int | None = None
    seed: int = 0
    integrator: str = "nee"
    sort_materials: bool = True
    compact: bool = True
    russian_roulette: bool = False
    rr_depth: int = 3
    antialias: bool = True
    first_hit_cache: bool = True
    sampler: str = "sobol"
    batch_spp: int | None = None
    memory_budget_mb: int | None = None
    accel: str = "auto"
    dtype: str | None = None
    compile: bool = False
    gradients: str = "replay"
    limits: Limits = field(default_factory=Limits)
    tracer: TracerOptions = field(default_factory=TracerOptions)

    def validate(self) -> "RenderSettings":
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            # The random streams hash 32 bits of it: a larger seed would repeat a smaller one's image.
            raise ConfigError(f"seed must be an integer in [0, 2**32), got {self.seed!r}")
        if self.spp is not None and not 1 <= int(self.spp) <= MAX_SPP:
            raise ConfigError(f"spp must lie in [1, 2**32] (the random streams hash 32 bits of the sample "
                              f"index), got {self.spp}")
        if not isinstance(self.limits, Limits):
            raise ConfigError(f"limits must be a torchpt.limits.Limits, got {type(self.limits).__name__}")
        self.limits.validate()
        if self.max_depth is not None and int(self.max_depth) < 1:
            raise ConfigError(f"max_depth must be >= 1, got {self.max_depth}")
        if self.max_depth is not None and int(self.max_depth) > self.limits.max_depth:
            raise ConfigError(over_limit("max_depth", int(self.max_depth), self.limits.max_depth, "max_depth"))
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"unknown integrator {self.integrator!r}; known: {', '.join(INTEGRATORS)}")
        if self.sampler not in SAMPLERS:
            raise ConfigError(f"unknown sampler {self.sampler!r}; known: {', '.join(SAMPLERS)}")
        if self.batch_spp is not None and int(self.batch_spp) < 1:
            raise ConfigError(f"batch_spp must be >= 1, got {self.batch_spp}")
        if self.rr_depth < 1:
            raise ConfigError(f"rr_depth must be >= 1, got {self.rr_depth}")
        if self.dtype not in (None, "float32", "float64"):
            raise ConfigError(f"dtype must be 'float32', 'float64' or null (the scene's), got {self.dtype!r}")
        if self.accel not in ACCELERATORS + ("bruteforce",):
            raise ConfigError(f"unknown accel {self.accel!r}; known: {', '.join(ACCELERATORS)}")
        if not isinstance(self.compile, bool):
            raise ConfigError(f"compile must be true or false, got {self.compile!r}")
        if self.gradients not in GRADIENT_MODES:
            raise ConfigError(f"unknown gradients {self.gradients!r}; known: {', '.join(GRADIENT_MODES)}")
        if self.memory_budget_mb is not None and self.memory_budget_mb < 1:
            raise ConfigError(f"memory_budget_mb must be >= 1, got {self.memory_budget_mb}")
        if not isinstance(self.tracer, TracerOptions):
            raise ConfigError(f"tracer must be a TracerOptions, got {type(self.tracer).__name__}")
        return self

    def tracing_dtype(self, scene_dtype: Any = None) -> Any:
        """The torch dtype a render traces in: ``dtype`` when set, else float64 for a
        float64 scene (``scene_dtype``, its materials' dtype) and float32 for any other."""
        import torch

        if self.dtype is not None:
            return torch.float64 if self.dtype == "float64" else torch.float32
        return torch.float64 if scene_dtype == torch.float64 else torch.float32


INTEGRATORS = ("nee", "naive")
# The random streams hash 32 bits of a sample's index: sample 2**32 would repeat sample 0.
MAX_SPP = 2**32
SAMPLERS = ("independent", "sobol")
GRADIENT_MODES = ("replay", "autograd")  # see RenderSettings.gradients and torchpt.gradients


@dataclass
class OutputSettings:
    """What to write. tonemap: 'clamp' | 'reinhard' | 'aces'; exposure in stops."""

    out: str = "out"
    name: str | None = None
    tonemap: str = "clamp"
    exposure: float = 0.0
    aovs: bool = True


@dataclass
class RenderConfig:
    """A render job, as in ``configs/render/*.yaml``."""

    scene: str = "cornell"
    device: str = "auto"
    resolution: tuple[int, int] | None = None
    render: RenderSettings = field(default_factory=RenderSettings)
    output: OutputSettings = field(default_factory=OutputSettings)
    denoise: dict[str, Any] | None = None  # None: off; a dict of denoiser settings: on


class _Loader(BoundedSafeLoader):
    """YAML for settings: integers are plain decimal and booleans are true/false. (YAML
    1.1 would read ``0x3`` as hexadecimal 3, ``1:30`` as 90, ``010`` as 8 and ``no`` as
    false; here they stay strings, so a value like ``resolution: 0x3`` is reported as
    written and ``--set output.name=no`` names the files ``no.*``. Boolean settings still
    take yes/no/on/off.) A key given twice in one mapping is an error: YAML would keep
    the last silently, and a second ``render:`` would drop the whole first block."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            first: dict[str, yaml.Node] = {}
            for key, _ in node.value:
                if not isinstance(key, yaml.ScalarNode) or key.tag == "tag:yaml.org,2002:merge":
                    continue
                if key.value in first:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key.value!r} (first on line {first[key.value].start_mark.line + 1})",
                        key.start_mark)
                first[key.value] = key
        return super().construct_mapping(node, deep)


_INT, _BOOL = "tag:yaml.org,2002:int", "tag:yaml.org,2002:bool"
_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag not in (_INT, _BOOL)]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_Loader.add_implicit_resolver(_INT, re.compile(r"^[-+]?(?:0|[1-9][0-9_]*)$"), list("-+0123456789"))
_Loader.add_implicit_resolver(_BOOL, re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF"))


def yaml_error(e: yaml.YAMLError) -> tuple[int | None, int | None, str]:
    """(line, column, problem) of a YAML syntax error, 1-based, on one line
    (the problem says where an unclosed construct started)."""
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    problem = getattr(e, "problem", None)
    if not problem:
        problem = " ".join(part.strip() for part in str(e).splitlines() if part.strip())
    context, cmark = getattr(e, "context", None), getattr(e, "context_mark", None)
    if context and cmark is not None and cmark is not mark:
        problem += f" ({context} started on line {cmark.line + 1}, column {cmark.column + 1})"
    if mark is None:
        return None, None, problem
    return mark.line + 1, mark.column + 1, problem


def parse_resolution(value: Any, key: str) -> tuple[int, int]:
    """``WxH`` (or a list of two numbers) -> (width, height), both positive integers."""
    expect = "expected WxH, e.g. 640x480"
    if isinstance(value, str):
        parts: list[Any] = value.lower().replace("x", " ").split()
    elif isinstance(value, (list, tuple)):
        parts = list(value)
    else:
        raise ConfigError(f"{key}: invalid value {value!r} ({expect})")
    dims = []
    for v in parts:
        if isinstance(v, bool) or (isinstance(v, float) and not v.is_integer()):
            raise ConfigError(f"{key}: invalid value {value!r} ({expect})")
        try:
            dims.append(int(v))
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: invalid value {value!r} ({expect})") from None
    if len(dims) != 2:
        raise ConfigError(f"{key}: invalid value {value!r} ({expect}: a width and a height)")
    if min(dims) <= 0:
        raise ConfigError(f"{key}: invalid value {value!r}: width and height must be positive ({expect})")
    return dims[0], dims[1]


def coerce_value(value: Any, typ: Any, key: str) -> Any:
    """``value`` (from YAML or ``--set``) as a setting of type ``typ`` (a dataclass field's
    annotation, e.g. ``"int | None"``), or a ConfigError naming ``key``."""
    t = str(typ)
    if value is None:
        if "None" in t or typ is Any:
            return None
        raise ConfigError(f"{key}: null is not allowed")
    base = t.removesuffix(" | None")
    if base.startswith("list[") and base.endswith("]"):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: invalid value {value!r} (expected a list)")
        return [coerce_value(v, base[5:-1], f"{key}[{i}]") for i, v in enumerate(value)]
    if base.startswith("dict["):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: invalid value {value!r} (expected a mapping)")
        return value
    try:
        if "bool" in t and not isinstance(value, bool):
            if isinstance(value, str) and value.lower() in ("true", "yes", "on", "1"):
                return True
            if isinstance(value, str) and value.lower() in ("false", "no", "off", "0"):
                return False
            raise ValueError
        if "bool" in t:
            return value
        if t in ("str", "str | None"):
            # YAML reads `name: 2024` as a number where text belongs: keep its text. A list,
            # mapping or boolean is a mistake (it would fail later, deep in a path or lookup).
            if isinstance(value, bool) or not isinstance(value, (str, int, float)):
                raise ValueError
            return value if isinstance(value, str) else str(value)
        if isinstance(value, bool) and ("int" in t or "float" in t):
            raise ValueError  # int(True) would pass `spp: true` off as 1 sample
        if "int" in t and "tuple" not in t:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        if "float" in t:
            number = float(value)
            if not math.isfinite(number):
                raise ValueError  # a setting is never inf or NaN (and "1e400" is text beyond every float)
            return number
        if "tuple[int, int]" in t:
            return parse_resolution(value, key)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: invalid value {value!r} (expected {t})") from None
    return value


def coerce_bool(value: Any, key: str) -> bool:
    """``value`` as a boolean setting: true/false, or the text yes/no/on/off/true/false/1/0;
    anything else is a ConfigError naming ``key``."""
    return coerce_value(value, "bool", key)


def apply_mapping(obj: Any, data: dict[str, Any], prefix: str = "") -> None:
    """Set dataclass fields of ``obj`` from ``data``, recursing into nested dataclasses."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(f"unknown key {full!r}; known: {', '.join(sorted(fields))}")
        cur = getattr(obj, key)
        if dataclasses.is_dataclass(cur) and cur.__dataclass_params__.frozen:
            setattr(obj, key, _replaced(cur, value, full + "."))
        elif dataclasses.is_dataclass(cur):
            apply_mapping(cur, value, full + ".")
        elif key == "denoise":
            if value is True:
                value = {}
            elif value is False:
                value = None
            elif value is not None and not isinstance(value, dict):
                raise ConfigError(f"{full}: expected true/false or a mapping of denoiser settings")
            if isinstance(value, dict) and isinstance(cur, dict):
                # `--set denoise.levels=3` changes one setting, as `--set render.spp=3` does,
                # rather than dropping the config file's other denoiser settings.
                value = {**cur, **value}
            setattr(obj, key, value)
        else:
            setattr(obj, key, coerce_value(value, fields[key].type, full))


def _replaced(obj: Any, data: dict[str, Any], prefix: str) -> Any:
    """A frozen dataclass ``obj`` with the fields in ``data`` replaced (keys checked and
    values coerced as :func:`apply_mapping` does; its own checks become ConfigErrors)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.')}: expected a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in data.items():
        if key not in fields:
            raise ConfigError(f"unknown key {prefix + key!r}; known: {', '.join(sorted(fields))}")
        changes[key] = coerce_value(value, fields[key].type, prefix + key)
    try:
        return dataclasses.replace(obj, **changes)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{prefix.rstrip('.')}: {e}") from None


def read_yaml_file(path: str | Path) -> dict[str, Any]:
    """The mapping in a YAML config file; ConfigError naming the file if it is missing or invalid."""
    return _read_yaml_lines(Path(path))[0]


def _read_yaml_lines(p: Path) -> tuple[dict[str, Any], dict[str, int]]:
    """(the mapping in the config file ``p``, {dotted key: its line}). The file is read
    within the default :class:`~torchpt.limits.Limits` (its own ``limits:`` cannot
    loosen the bounds it is read under)."""
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    text = read_text(p, ConfigError, allow_empty=True)
    lines: dict[str, int] = {}
    with guarded(p, ConfigError):
        try:
            loader = _Loader(text)
            try:
                node = loader.get_single_node()
                data = {} if node is None else loader.construct_document(node)
            finally:
                loader.dispose()
        except yaml.YAMLError as e:
            line, column, problem = yaml_error(e)
            where = str(p) if line is None else f"{p}:{line}:{column}"
            raise ConfigError(f"{where}: invalid YAML: {problem}") from None
    data = data or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level, got {type(data).__name__}")
    _key_lines(node, "", lines)
    return data, lines


def _key_lines(node: Any, prefix: str, out: dict[str, int]) -> None:
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            if isinstance(k, yaml.ScalarNode):
                out.setdefault(prefix + k.value, k.start_mark.line + 1)
                _key_lines(v, prefix + k.value + ".", out)


def _line_of_key(message: str, lines: dict[str, int], section: str = "") -> int | None:
    """The line of the longest dotted key of ``lines`` that ``message`` names (under ``section``)."""
    best = None
    for key in sorted(lines, key=len, reverse=True):
        short_key = key[len(section):] if section and key.startswith(section) else None
        for k in (key, short_key):
            if k and re.search(rf"(?<![\w.]){re.escape(k)}(?![\w])", message):
                return lines[key]
    return best


def load_render_config(path: str | Path) -> RenderConfig:
    p = Path(path)
    data, lines = _read_yaml_lines(p)
    cfg = RenderConfig()
    try:
        apply_mapping(cfg, data)
    except ConfigError as e:
        hint = ""
        if {"camera", "objects", "materials"} & set(data):
            # A scene file handed to --config: say so, rather than only "unknown key 'name'".
            hint = f" ({p.name} looks like a scene file: render it as `torchpt render {p}`)"
        line = _line_of_key(str(e), lines)
        raise ConfigError(f"{p}{'' if line is None else f':{line}'}: {e}{hint}") from None
    try:  # ranges too, so that a bad value names the file (and line) it came from
        cfg.render.validate()
    except ConfigError as e:
        line = _line_of_key(str(e), {k: v for k, v in lines.items() if k.startswith("render.")}, "render.")
        raise ConfigError(f"{p}{'' if line is None else f':{line}'}: render: {e}") from None
    return cfg


def apply_override(cfg: Any, assignment: str) -> None:
    """Apply one ``dotted.key=value`` override (value parsed as YAML)."""
    if "=" not in assignment:
        raise ConfigError(f"override {assignment[:80]!r} is not of the form key=value")
    key, raw = assignment.split("=", 1)
    try:
        value = load_yaml(raw, loader=_Loader) if raw else None
    except (RecursionError, MemoryError, ValueError, OverflowError) as e:
        raise ConfigError(f"override {key.strip()!r}: cannot read the value ({type(e).__name__})") from None
    except yaml.YAMLError as e:
        _, column, problem = yaml_error(e)
        at = "" if column is None else f" at column {column} of the value"
        shown = assignment if len(assignment) <= 80 else assignment[:80] + "..."
        raise ConfigError(f"override {shown!r}: invalid YAML{at}: {problem}") from None
    parts = key.strip().split(".")
    nested: Any = value
    for part in reversed(parts):
        nested = {part: nested}
    apply_mapping(cfg, nested)
