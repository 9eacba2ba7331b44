"""torchpt's native YAML scene format -> :class:`~torchpt.scene.Scene`.

Every key is documented in ``docs/scenes.md``. The file is composed by
:func:`torchpt.input_guard.compose_yaml` (bounded nesting, values and aliases; no tags
beyond plain YAML's) so that every node keeps its line: unknown keys, wrong types and
bad values are :class:`SceneError` s naming the key, the file and the line.

Shape (defaults in brackets)::

    name: cornell                       # [file stem] base name of output images
    camera:                             # keys map onto torchpt.camera.Camera
      eye: [0, 5, 10.5]                 # [0, 5, 10.5]
      lookat: [0, 5, 0]                 # [0, 5, 0]
      up: [0, 1, 0]                     # [0, 1, 0]
      fov_y: 90                         # [90] full vertical field of view, degrees
      resolution: [256, 256]            # [256, 256] width, height
      aperture: 0.0                     # [0] thin-lens radius
      focal_distance: null              # [null = |lookat - eye|]
    render: {spp: 16, depth: 8}         # [16, 8]
    materials:                          # name -> {type: <registry type>, params...}; optional
                                        # when every mesh keeps its file's materials
      light: {type: emitter, emission: [5, 5, 5]}
      white: {type: diffuse, color: 0.98, textures: {base_color: wood.png}}
    objects:                            # required, a list
      - {type: cube, material: light, translate: [0, 10, 0], rotate: [0, 0, 0], scale: [3, 0.3, 3]}
      - {type: mesh, file: ../assets/bunny.obj, material: white, scale: 0.5, name: bunny}
      - {type: mesh, file: chair.glb}   # no material (or material: from_file): the file's own
    background: {image: sky.hdr, scale: 1.0}   # or {color: [r, g, b]}; [none = black]
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from torchpt.config import MAX_SPP
from torchpt.environment import Environment
from torchpt.errors import SceneError, TorchptError
from torchpt.geometry.transforms import trs
from torchpt.input_guard import compose_yaml, guarded, read_text, short
from torchpt.io.imported import MeshImporter, problem_in
from torchpt.io.mesh import MeshData, load_mesh
from torchpt.io.paths import resolve_asset
from torchpt.limits import DEFAULT_LIMITS, Limits, over_limit
from torchpt.camera import Camera
from torchpt.scene import Scene
from torchpt.scene_builder import SceneBuilder
from torchpt.textures import load_texture

TOP_KEYS = ("name", "camera", "render", "materials", "objects", "background")
CAMERA_KEYS = ("eye", "lookat", "up", "fov_y", "resolution", "aperture", "focal_distance")
RENDER_KEYS = ("spp", "depth")
OBJECT_KEYS = ("type", "material", "file", "translate", "rotate", "scale", "name")
OBJECT_TYPES = ("cube", "sphere", "mesh")
TEXTURE_SLOTS = ("base_color", "normal", "roughness_metallic", "emission")
BACKGROUND_KEYS = ("image", "color", "scale")
#: ``material: from_file`` (or no ``material``) on a mesh: the file's own materials.
FROM_FILE = "from_file"


def _beyond_float(text: str) -> bool:
    """Whether ``text`` (YAML 1.1 reads ``1e400`` as text: no dot) spells a number past every float."""
    try:
        return math.isinf(float(text)) and "inf" not in text.lower()
    except ValueError:
        return False


class _Reader:
    def __init__(self, path: Path, limits: Limits) -> None:
        self.path = path
        self.label = str(path)
        self.dir = path.parent
        self.limits = limits
        # One per load: a constructor caches every node it has built.
        self.constructor = yaml.constructor.SafeConstructor()

    # -- helpers --------------------------------------------------------------------------
    def error(self, message: str, node: Node | None = None) -> SceneError:
        return SceneError(message, self.label, None if node is None else node.start_mark.line + 1)

    def mapping(self, node: Node, where: str, known: tuple[str, ...] | None) -> dict[str, tuple[Node, Node]]:
        """``{key: (key_node, value_node)}``; unknown (when ``known`` is given) and repeated keys are errors."""
        if not isinstance(node, MappingNode):
            raise self.error(f"{where} must be a mapping, got {self._kind(node)}", node)
        out: dict[str, tuple[Node, Node]] = {}
        for k, v in node.value:
            if not isinstance(k, ScalarNode) or k.tag != "tag:yaml.org,2002:str":
                raise self.error(f"{where}: keys must be strings, got {self._kind(k)}", k)
            key = k.value
            if key in out:
                raise self.error(f"{where}: duplicate key {key!r} (first on line {out[key][0].start_mark.line + 1})", k)
            if known is not None and key not in known:
                raise self.error(f"unknown key {key!r} in {where}; known: {', '.join(known)}", k)
            out[key] = (k, v)
        return out

    @staticmethod
    def _kind(node: Node) -> str:
        if isinstance(node, MappingNode):
            return "a mapping"
        if isinstance(node, SequenceNode):
            return "a list"
        return short(node.value, 40)

    def plain(self, node: Node) -> Any:
        return self.constructor.construct_object(node, deep=True)

    def number(self, node: Node, key: str) -> float:
        v = self.plain(node)
        if isinstance(v, str) and _beyond_float(v):
            raise self.error(f"{key}: the number {short(v)} is beyond the float range", node)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.error(f"{key} must be a number, got {self._kind(node)}", node)
        if not math.isfinite(v):
            raise self.error(f"{key} must be finite, got {v}", node)
        return float(v)

    def integer(self, node: Node, key: str) -> int:
        v = self.plain(node)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(f"{key} must be an integer, got {self._kind(node)}", node)
        return int(v)

    def vector(self, node: Node, key: str, n: int = 3) -> tuple[float, ...]:
        if not isinstance(node, SequenceNode) or len(node.value) != n:
            got = f"{len(node.value)} values" if isinstance(node, SequenceNode) else self._kind(node)
            raise self.error(f"{key} must be a list of {n} numbers, got {got}", node)
        return tuple(self.number(c, key) for c in node.value)

    def rgb_or_number(self, node: Node, key: str) -> float | tuple[float, ...]:
        """One number or three (a grey or an RGB value), finite and >= 0."""
        values = (self.number(node, key),) if isinstance(node, ScalarNode) else self.vector(node, key)
        if min(values) < 0:
            raise self.error(f"{key} must be >= 0, got {self.plain(node)!r}", node)
        return values[0] if len(values) == 1 else values

    def string(self, node: Node, key: str) -> str:
        v = self.plain(node)
        if not isinstance(v, str) or not v:
            raise self.error(f"{key} must be a non-empty string, got {self._kind(node)}", node)
        return v

    def file(self, node: Node, key: str) -> Path:
        raw = self.string(node, key)
        found, tried = resolve_asset(raw, self.dir, bare_name_fallback=False)
        if found is None:
            raise self.error(f"{key}: file not found: {raw!r} (tried {tried[0]})", node)
        return found

    def _no_bools(self, node: Node, key: str) -> None:
        """YAML turns yes/no/true/false into booleans; never let one pass as the number 1 or 0."""
        if isinstance(node, ScalarNode) and node.tag == "tag:yaml.org,2002:bool":
            raise self.error(f"{key} must not be a boolean, got {node.value!r}", node)
        if isinstance(node, SequenceNode):
            for c in node.value:
                self._no_bools(c, key)

    # -- sections -------------------------------------------------------------------------
    def camera(self, node: Node) -> Camera:
        keys = self.mapping(node, "camera", CAMERA_KEYS)
        kw: dict[str, Any] = {}
        for k in ("eye", "lookat", "up"):
            if k in keys:
                kw[k] = self.vector(keys[k][1], f"camera.{k}")
        if "fov_y" in keys:
            kw["fov_y"] = self.number(keys["fov_y"][1], "camera.fov_y")
        if "resolution" in keys:
            rn = keys["resolution"][1]
            if not isinstance(rn, SequenceNode) or len(rn.value) != 2:
                raise self.error("camera.resolution must be [width, height]", rn)
            kw["width"], kw["height"] = (self.integer(c, "camera.resolution") for c in rn.value)
            for side, c in zip((kw["width"], kw["height"]), rn.value):
                if side > self.limits.max_resolution:
                    raise self.error(over_limit("camera.resolution: a side", side, self.limits.max_resolution,
                                                "max_resolution"), c)
        if "aperture" in keys:
            kw["aperture"] = self.number(keys["aperture"][1], "camera.aperture")
        if "focal_distance" in keys:
            fn = keys["focal_distance"][1]
            kw["focal_distance"] = None if self.plain(fn) is None else self.number(fn, "camera.focal_distance")
        try:
            return Camera(**kw)
        except ValueError as e:
            msg = str(e)
            blame = {"field of view": "fov_y", "resolution": "resolution", "aperture": "aperture",
                     "focal distance": "focal_distance", "camera up": "up", "lookat": "lookat"}
            at = next((keys[k][1] for s, k in blame.items() if s in msg and k in keys), node)
            raise self.error(f"camera: {msg}", at) from None

    def render(self, node: Node, builder: SceneBuilder) -> None:
        keys = self.mapping(node, "render", RENDER_KEYS)
        if "spp" in keys:
            builder.spp = self.integer(keys["spp"][1], "render.spp")
            if not 1 <= builder.spp <= MAX_SPP:
                raise self.error(f"render.spp must lie in [1, 2**32], got {builder.spp}", keys["spp"][1])
        if "depth" in keys:
            builder.max_depth = self.integer(keys["depth"][1], "render.depth")
            if builder.max_depth < 1:
                raise self.error(f"render.depth must be >= 1, got {builder.max_depth}", keys["depth"][1])
            if builder.max_depth > self.limits.max_depth:
                raise self.error(over_limit("render.depth", builder.max_depth, self.limits.max_depth, "max_depth"),
                                 keys["depth"][1])

    def materials(self, node: Node, builder: SceneBuilder) -> tuple[dict[str, int], dict[int, dict[str, Path]]]:
        entries = self.mapping(node, "materials", None)
        if not entries:
            raise self.error("materials must define at least one material", node)
        ids: dict[str, int] = {}
        textures: dict[int, dict[str, Path]] = {}
        for name, (knode, mnode) in entries.items():
            where = f"material {name!r}"
            if name == FROM_FILE:
                raise self.error(f"{FROM_FILE!r} is reserved (material: {FROM_FILE} selects a mesh file's own "
                                 "materials); choose another material name", knode)
            keys = self.mapping(mnode, where, None)
            if "type" not in keys:
                raise self.error(f"{where} lacks 'type'", mnode)
            type_name = self.string(keys["type"][1], f"{where}: type")
            params = {}
            for k, (_, vnode) in keys.items():
                if k in ("type", "textures"):
                    continue
                self._no_bools(vnode, f"{where}: {k}")
                params[k] = self.plain(vnode)
            try:
                mid = builder.add_material(type_name, name=name, **params)
            except ValueError as e:
                msg = str(e)
                at = mnode
                if msg.startswith("unknown material type"):
                    at = keys["type"][1]
                else:
                    for k in params:
                        if msg.startswith(f"{k}:") or f"{k!r}" in msg:
                            at = keys[k][0]
                            break
                raise self.error(f"{where}: {msg}", at) from None
            ids[name] = mid
            if "textures" in keys:
                tkeys = self.mapping(keys["textures"][1], f"{where}: textures", TEXTURE_SLOTS)
                textures[mid] = {slot: self.file(v, f"{where}: textures.{slot}") for slot, (_, v) in tkeys.items()}
                for slot, (_, v) in tkeys.items():
                    try:
                        builder.set_texture(mid, slot, textures[mid][slot])
                    except TorchptError as e:
                        raise self.error(f"{where}: textures.{slot}: cannot use {textures[mid][slot].name!r}: {e}",
                                         v) from None
        return ids, textures

    def objects(self, node: Node, builder: SceneBuilder, ids: dict[str, int]) -> MeshImporter:
        if not isinstance(node, SequenceNode) or not node.value:
            raise self.error("objects must be a non-empty list", node)
        meshes: dict[Path, MeshData] = {}
        importer = MeshImporter(builder)
        for i, onode in enumerate(node.value):
            where = f"objects[{i}]"
            keys = self.mapping(onode, where, OBJECT_KEYS)
            if "type" not in keys:
                raise self.error(f"{where} lacks 'type'", onode)
            tnode = keys["type"][1]
            kind = self.string(tnode, f"{where}.type")
            if kind not in OBJECT_TYPES:
                raise self.error(f"{where}.type must be one of {', '.join(OBJECT_TYPES)}, got {kind!r}", tnode)
            if kind == "mesh" and "file" not in keys:
                raise self.error(f"{where}: a mesh needs 'file'", onode)
            if kind != "mesh" and "file" in keys:
                raise self.error(f"{where}: 'file' is only for type mesh", keys["file"][0])
            if "material" not in keys and kind != "mesh":
                raise self.error(f"{where} lacks 'material'", onode)
            mnode = keys["material"][1] if "material" in keys else onode
            mname = self.string(mnode, f"{where}.material") if "material" in keys else FROM_FILE
            if mname == FROM_FILE and kind != "mesh":
                raise self.error(f"{where}: material {FROM_FILE} is only for meshes", mnode)
            if mname not in ids and mname != FROM_FILE:
                raise self.error(f"{where}: material {mname!r} is not defined; defined: "
                                 f"{', '.join(ids) or 'none'} (or {FROM_FILE} for a mesh)", mnode)
            translate = self.vector(keys["translate"][1], f"{where}.translate") if "translate" in keys else (0, 0, 0)
            rotate = self.vector(keys["rotate"][1], f"{where}.rotate") if "rotate" in keys else (0, 0, 0)
            scale: tuple[float, ...] = (1.0, 1.0, 1.0)
            if "scale" in keys:
                snode = keys["scale"][1]
                if isinstance(snode, ScalarNode):
                    scale = (self.number(snode, f"{where}.scale"),) * 3
                else:
                    scale = self.vector(snode, f"{where}.scale")
            name = self.string(keys["name"][1], f"{where}.name") if "name" in keys else f"object{i}:{kind}"
            m = trs(translate, rotate, scale)
            try:
                if kind == "sphere":
                    builder.add_sphere(m, ids[mname])
                elif kind == "cube":
                    builder.add_cube(m, ids[mname], name=name)
                else:
                    fnode = keys["file"][1]
                    fpath = self.file(fnode, f"{where}.file")
                    key = fpath.resolve()
                    if key not in meshes:
                        try:
                            meshes[key] = load_mesh(fpath, self.limits)
                        except SceneError as e:
                            raise self.error(f"{where}: cannot use mesh {fpath.name!r}: {problem_in(e, fpath)}",
                                             fnode) from None
                    try:
                        from_file = mname == FROM_FILE
                        importer.add(meshes[key], m, None if from_file else ids[mname], name, file_materials=from_file)
                    except SceneError as e:
                        raise self.error(f"{where}: cannot use the materials of {fpath.name!r}: "
                                         f"{problem_in(e, fpath)}", mnode) from None
            except ValueError as e:
                at = keys["scale"][1] if "singular" in str(e) and "scale" in keys else onode
                raise self.error(f"{where}: {e}", at) from None
        return importer

    # -- the whole file -------------------------------------------------------------------
    def load(self) -> Scene:
        text = read_text(self.path, SceneError)
        try:
            root = compose_yaml(text, self.limits)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
            problem = getattr(e, "problem", None) or str(e)
            context, cmark = getattr(e, "context", None), getattr(e, "context_mark", None)
            if context and cmark is not None and cmark is not mark:
                problem += f" ({context} started on line {cmark.line + 1})"
            raise SceneError(f"invalid YAML: {problem}", self.label,
                             None if mark is None else mark.line + 1) from None
        if root is None:
            raise SceneError("the scene file holds no YAML document (only comments?)", self.label, 1)
        top = self.mapping(root, "the scene", TOP_KEYS)
        if "objects" not in top:
            raise self.error("the scene lacks 'objects'", root)
        builder = SceneBuilder(name=self.path.stem, source=str(self.path), limits=self.limits)
        if "name" in top:
            builder.name = self.string(top["name"][1], "name")
        if "camera" in top:
            builder.camera = self.camera(top["camera"][1])
        if "render" in top:
            self.render(top["render"][1], builder)
        ids, textures = self.materials(top["materials"][1], builder) if "materials" in top else ({}, {})
        textures.update(self.objects(top["objects"][1], builder, ids).textures)
        background = None
        if "background" in top:
            bnode = top["background"][1]
            bkeys = self.mapping(bnode, "background", BACKGROUND_KEYS)
            if ("image" in bkeys) == ("color" in bkeys):
                raise self.error("background needs exactly one of 'image' (a lat-long map) or 'color'", bnode)
            scale: Any = 1.0
            if "scale" in bkeys:
                scale = self.rgb_or_number(bkeys["scale"][1], "background.scale")
            try:
                if "image" in bkeys:
                    bpath = self.file(bkeys["image"][1], "background.image")
                    background = {"image": bpath}
                    try:
                        image, _ = load_texture(bpath, srgb=True, limits=self.limits)
                        builder.background = Environment.from_image(image, scale, source=str(bpath))
                    except TorchptError as e:
                        raise self.error(f"background.image: cannot use {bpath.name!r}: {e}", bkeys["image"][1]) from None
                else:
                    color = self.rgb_or_number(bkeys["color"][1], "background.color")
                    background = {"color": color}
                    c = torch.as_tensor(color, dtype=torch.float32) * torch.as_tensor(scale, dtype=torch.float32)
                    builder.background = Environment.constant(c)
            except (ValueError, TypeError) as e:
                if isinstance(e, SceneError):
                    raise
                raise self.error(f"background: {e}", bnode) from None
        try:
            scene = builder.build()
        except ValueError as e:
            raise self.error(str(e)) from None
        scene.info["textures"] = textures
        scene.info["background"] = background
        return scene


def load_yaml_scene(path: str | Path, limits: Limits | None = None) -> Scene:
    """Load a YAML scene within ``limits`` (default :data:`~torchpt.limits.DEFAULT_LIMITS`).
    Raises :class:`SceneError` naming key, file and line on any problem."""
    path = Path(path)
    if not path.is_file():
        raise SceneError("scene file not found", path)
    with guarded(path, SceneError):
        return _Reader(path, limits or DEFAULT_LIMITS).load()
