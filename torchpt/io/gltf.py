"""glTF 2.0 files (``.gltf`` with its buffers, or ``.glb``) -> mesh parts and materials.

torchpt reads glTF itself instead of through trimesh. trimesh 5 drops the ``TANGENT``
attribute, drops the UVs of primitives that have no material, ignores every material
extension (emissive strength, ior, transmission), and without Pillow loses all
materials and UVs. Reading the format needs little code: a JSON header, binary
buffers, typed accessors and a node tree. The reader covers the core specification:

* every node of the default scene (or, with no ``scenes``, every root node), under its
  world transform (``matrix`` or TRS). Instanced meshes are repeated. A node whose
  transform mirrors (negative determinant) has its winding reversed, as the
  specification says.
* triangle primitives (modes 4, 5 and 6; points and lines are skipped with a warning),
  indexed or not, with ``POSITION``, ``NORMAL``, ``TEXCOORD_0`` (flipped to the OBJ
  convention, v -> 1 - v) and ``TANGENT``; normalised integer and sparse accessors.
* materials, mapped by :func:`_Reader.material` (table in ``docs/scenes.md``): their
  textures are file references or embedded bytes (``bufferView`` or ``data:`` URIs).

Skins, morph targets and animations are not read: the rest pose is rendered. Files
that require a compression extension (Draco, meshopt) or one that changes the
geometry raise :class:`SceneError`.
"""

from __future__ import annotations

import base64
import json
import math
import re
import struct
from pathlib import Path
from typing import Any
from urllib.parse import unquote

import numpy as np

from torchpt.errors import SceneError
from torchpt.input_guard import guarded, keyword, line_of, short
from torchpt.io.imported import ImportedMaterial, Part, TextureRef, clamp_unit
from torchpt.limits import DEFAULT_LIMITS, Limits, over_limit

_JSON_CHUNK, _BIN_CHUNK = 0x4E4F534A, 0x004E4942
_DTYPES = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NORMALIZE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_TRIANGLES, _STRIP, _FAN = 4, 5, 6
_REPEAT, _CLAMP, _MIRROR = 10497, 33071, 33648
#: Required extensions the reader can honour. The material ones only change how a
#: material is mapped (their notes say how); any other required extension is an error.
_READABLE_REQUIRED = ("KHR_mesh_quantization", "KHR_texture_transform")
#: glTF's default material, for primitives without one (specification, section 3.9.6).
DEFAULT_MATERIAL = ImportedMaterial(name="default", type="pbr",
                                    params={"color": (1.0, 1.0, 1.0), "metallic": 1.0, "roughness": 1.0})
#: Below this roughness (alpha = 1e-3) GGX is clamped anyway: use the smooth dielectric.
_SMOOTH_ROUGHNESS = 0.03


def _unit(x: Any) -> float:
    return min(max(float(x), 0.0), 1.0)


def _quaternion_matrix(q) -> np.ndarray:
    x, y, z, w = (float(c) for c in q)
    s = math.sqrt(x * x + y * y + z * z + w * w)
    if s == 0.0:
        return np.eye(3)
    x, y, z, w = x / s, y / s, z / s, w / s
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def node_matrix(node: dict[str, Any]) -> np.ndarray:
    """A node's local transform (4, 4): its ``matrix`` (column-major) or T · R · S."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    m = np.eye(4)
    m[:3, :3] = _quaternion_matrix(node.get("rotation", (0, 0, 0, 1))) * np.asarray(node.get("scale", (1, 1, 1)),
                                                                                   dtype=np.float64)
    m[:3, 3] = np.asarray(node.get("translation", (0, 0, 0)), dtype=np.float64)
    return m


class _Reader:
    def __init__(self, path: Path, limits: Limits = DEFAULT_LIMITS) -> None:
        self.path = path
        self.limits = limits
        self.triangles = 0  # declared so far, checked against limits.max_triangles
        self.dir = path.parent
        self.bin: bytes | None = None
        self._buffers: dict[int, bytes] = {}
        self._images: dict[int, TextureRef] = {}
        self.gltf = self._header(path.read_bytes())
        self.notes: list[str] = []  # file-level things that were ignored (reported with the materials)
        if "KHR_lights_punctual" in self.gltf.get("extensionsUsed", []):
            self._note("KHR_lights_punctual lights ignored (emissive materials are lights)")

    def error(self, message: str) -> SceneError:
        return SceneError(message, self.path)

    # -- container --------------------------------------------------------------------------
    def _header(self, data: bytes) -> dict[str, Any]:
        if data[:4] == b"glTF":
            data = self._glb(data)
        try:
            gltf = json.loads(data.decode("utf-8-sig"))
        except UnicodeDecodeError as e:
            raise SceneError("invalid glTF: the JSON is not UTF-8 text", self.path, line_of(data, e.start)) from None
        except json.JSONDecodeError as e:
            raise SceneError(f"invalid glTF JSON: {e.msg} (column {e.colno})", self.path, e.lineno) from None
        if not isinstance(gltf, dict):
            raise self.error("invalid glTF: the JSON is not an object")
        version = str(gltf.get("asset", {}).get("version", ""))
        if not version.startswith("2"):
            shown = version if re.fullmatch(r"\d{1,3}(\.\d{1,3}){0,2}", version) else "(not shown)"
            raise self.error(f"glTF version {shown if version else '(none)'} is not supported (only 2.x)")
        unknown = [e for e in gltf.get("extensionsRequired", [])
                   if e not in _READABLE_REQUIRED and not e.startswith("KHR_materials_")]
        if unknown:
            raise self.error("the file requires glTF extension(s) torchpt cannot read: "
                             f"{', '.join(keyword(e) for e in unknown)}")
        return gltf

    def _glb(self, data: bytes) -> bytes:
        """The JSON chunk of a GLB container; keeps the BIN chunk in ``self.bin``."""
        if len(data) < 20:
            raise self.error(f"truncated GLB: {len(data)} bytes")
        version, length = struct.unpack_from("<II", data, 4)
        if version != 2:
            raise self.error(f"GLB container version {version} is not supported (only 2)")
        if length > len(data):
            raise self.error(f"truncated GLB: the header says {length} bytes, the file has {len(data)}")
        pos, chunks = 12, []
        while pos + 8 <= length:
            size, kind = struct.unpack_from("<II", data, pos)
            if pos + 8 + size > length:
                raise self.error(f"truncated GLB: a chunk of {size} bytes at byte {pos} runs past the end")
            chunks.append((kind, data[pos + 8:pos + 8 + size]))
            pos += 8 + size  # chunk lengths include their padding to 4 bytes
        if not chunks or chunks[0][0] != _JSON_CHUNK:
            raise self.error("invalid GLB: the first chunk is not JSON")
        self.bin = next((body for kind, body in chunks[1:] if kind == _BIN_CHUNK), None)
        return chunks[0][1]

    def _uri(self, uri: str, what: str) -> tuple[bytes | None, Path | None]:
        """(bytes of a data: URI, None) or (None, path of a relative file)."""
        if uri.startswith("data:"):
            head, _, body = uri.partition(",")
            if not head.endswith(";base64"):
                raise self.error(f"{what}: only base64 data URIs are supported")
            try:
                return base64.b64decode(body, validate=False), None
            except ValueError as e:
                raise self.error(f"{what}: bad base64 data: {e}") from None
        if "://" in uri:
            raise self.error(f"{what}: the uri is not a local file (only relative paths and data URIs)")
        p = Path(unquote(uri))
        return None, p if p.is_absolute() else self.dir / p

    def buffer(self, index: int) -> bytes:
        if index not in self._buffers:
            b = self.gltf["buffers"][index]
            if "uri" in b:
                data, p = self._uri(b["uri"], f"buffer {index}")
                if data is None:
                    if not p.is_file():
                        raise self.error(f"buffer {index}: file not found: {p}")
                    data = p.read_bytes()
            elif index == 0 and self.bin is not None:
                data = self.bin
            else:
                raise self.error(f"buffer {index} has no uri and the file has no binary chunk")
            if len(data) < int(b["byteLength"]):
                raise self.error(f"buffer {index} is truncated: {len(data)} of {b['byteLength']} bytes")
            self._buffers[index] = data
        return self._buffers[index]

    def view(self, index: int) -> tuple[memoryview, int | None]:
        v = self.gltf["bufferViews"][index]
        data = self.buffer(v["buffer"])
        start, length = int(v.get("byteOffset", 0)), int(v["byteLength"])
        if start < 0 or start + length > len(data):
            raise self.error(f"bufferView {index} lies outside buffer {v['buffer']} (truncated file?)")
        return memoryview(data)[start:start + length], v.get("byteStride")

    def _typed(self, view_index: int, offset: int, count: int, width: int, ctype: int, what: str) -> np.ndarray:
        """(count, width) values of component type ``ctype`` from a buffer view, honouring its stride."""
        if ctype not in _DTYPES:
            raise self.error(f"{what}: unknown componentType {ctype}")
        dtype = np.dtype(_DTYPES[ctype])
        view, stride = self.view(view_index)
        elem = dtype.itemsize * width
        stride = int(stride or elem)
        end = offset + stride * (count - 1) + elem if count else offset
        if offset < 0 or end > len(view):
            raise self.error(f"{what} reads past the end of bufferView {view_index} (truncated file?)")
        if count == 0:
            return np.zeros((0, width), dtype)
        raw = np.frombuffer(view, dtype=np.uint8, count=end - offset, offset=offset)
        rows = np.lib.stride_tricks.as_strided(raw, shape=(count, elem), strides=(stride, 1))
        return np.ascontiguousarray(rows).view(dtype).reshape(count, width)

    def accessor(self, index: int, what: str) -> np.ndarray:
        """Accessor ``index`` as (count, width): float64 for floats and normalised integers."""
        a = self.gltf["accessors"][index]
        what = f"accessor {index} ({what})"
        if a["type"] not in _WIDTH:
            raise self.error(f"{what}: type {a['type']} is not a vertex attribute or index type")
        width, ctype, count = _WIDTH[a["type"]], int(a["componentType"]), int(a["count"])
        if "bufferView" in a:
            arr = self._typed(a["bufferView"], int(a.get("byteOffset", 0)), count, width, ctype, what)
        else:
            arr = np.zeros((count, width), np.dtype(_DTYPES.get(ctype, "<f4")))
        if "sparse" in a:
            s = a["sparse"]
            n = int(s["count"])
            idx = self._typed(s["indices"]["bufferView"], int(s["indices"].get("byteOffset", 0)), n, 1,
                              int(s["indices"]["componentType"]), what + " sparse indices")[:, 0].astype(np.int64)
            if n and (idx.min() < 0 or idx.max() >= count):
                raise self.error(f"{what}: sparse indices out of range")
            arr = arr.copy()
            arr[idx] = self._typed(s["values"]["bufferView"], int(s["values"].get("byteOffset", 0)), n, width,
                                   ctype, what + " sparse values")
        if a.get("normalized") and ctype in _NORMALIZE:
            return np.maximum(arr.astype(np.float64) / _NORMALIZE[ctype], -1.0)
        return arr.astype(np.float64) if ctype == 5126 else arr

    # -- geometry ---------------------------------------------------------------------------
    def parts(self) -> list[Part]:
        g = self.gltf
        nodes = g.get("nodes", [])
        if g.get("scenes"):
            roots = g["scenes"][int(g.get("scene", 0))].get("nodes", [])
        else:
            children = {c for n in nodes for c in n.get("children", [])}
            roots = [i for i in range(len(nodes)) if i not in children]
        parts: list[Part] = []
        skipped = 0
        seen: set[int] = set()
        stack = [(int(r), np.eye(4)) for r in reversed(roots)]
        while stack:
            index, parent = stack.pop()
            if index in seen:
                raise self.error(f"node {index} is reached twice (a node may have one parent, and no cycles)")
            seen.add(index)
            node = nodes[index]
            world = parent @ node_matrix(node)
            if "mesh" in node:
                mesh = g["meshes"][node["mesh"]]
                for k, prim in enumerate(mesh["primitives"]):
                    part = self.primitive(prim, world, f"mesh {node['mesh']} primitive {k}")
                    if part is None:
                        skipped += 1
                    else:
                        parts.append(part)
                if mesh.get("weights") or any(p.get("targets") for p in mesh["primitives"]):
                    self._note("morph targets ignored: the base shape is rendered")
            if "skin" in node:
                self._note("skins ignored: the rest pose is rendered")
            stack.extend((int(c), world) for c in reversed(node.get("children", [])))
        if skipped:
            import warnings
            warnings.warn(f"{self.path}: skipped {skipped} point or line primitive(s) (only triangles render)",
                          stacklevel=3)
        return parts

    def _note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    def _count_of(self, accessor: Any) -> int | None:
        """The ``count`` an accessor declares (None: no accessor), read before its data."""
        if accessor is None:
            return None
        count = self.gltf["accessors"][int(accessor)].get("count", 0)
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise self.error(f"accessor {int(accessor)}: count must be a non-negative integer")
        return count

    def primitive(self, prim: dict[str, Any], world: np.ndarray, what: str) -> Part | None:
        mode = int(prim.get("mode", _TRIANGLES))
        if mode not in (_TRIANGLES, _STRIP, _FAN):
            return None
        attrs = prim["attributes"]
        if "POSITION" not in attrs:
            raise self.error(f"{what} has no POSITION")
        pos = self.accessor(attrs["POSITION"], "POSITION").astype(np.float64)
        n = pos.shape[0]

        def attribute(name: str, width: int) -> np.ndarray | None:
            if name not in attrs:
                return None
            a = self.accessor(attrs[name], name).astype(np.float64)
            if a.shape != (n, width):
                raise self.error(f"{what}: {name} has shape {a.shape}, expected ({n}, {width})")
            return a

        normals, uvs, tangents = attribute("NORMAL", 3), attribute("TEXCOORD_0", 2), attribute("TANGENT", 4)
        if "COLOR_0" in attrs:
            self._note("COLOR_0 vertex colours ignored")
        count = self._count_of(prim.get("indices"))
        declared = n if count is None else count
        self.triangles += max(declared - 2, 0) if mode != _TRIANGLES else declared // 3
        if self.triangles > self.limits.max_triangles:
            raise self.error(over_limit("the number of triangles", self.triangles, self.limits.max_triangles,
                                        "max_triangles"))
        idx = (self.accessor(prim["indices"], "indices")[:, 0].astype(np.int64) if "indices" in prim
               else np.arange(n, dtype=np.int64))
        if mode == _TRIANGLES:
            faces = idx[: idx.shape[0] // 3 * 3].reshape(-1, 3)
        elif mode == _STRIP:  # every other triangle of a strip is reversed to keep the winding
            k = np.arange(max(idx.shape[0] - 2, 0))
            faces = np.stack([idx[k], idx[k + 1 + k % 2], idx[k + 2 - k % 2]], axis=1)
        else:
            k = np.arange(1, max(idx.shape[0] - 1, 1))
            faces = np.stack([idx[k], idx[k + 1], np.full_like(k, idx[0] if idx.shape[0] else 0)], axis=1)
        if faces.size and (faces.min() < 0 or faces.max() >= n):
            raise self.error(f"{what}: vertex indices out of range (it has {n} vertices)")
        lin = world[:3, :3]
        det = float(np.linalg.det(lin))
        verts = pos @ lin.T + world[:3, 3]
        if normals is not None:
            if det != 0.0:
                normals = normals @ np.linalg.inv(lin)  # the inverse transpose, for row vectors
            normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
        if uvs is not None:
            uvs = np.stack([uvs[:, 0], 1.0 - uvs[:, 1]], axis=1)  # glTF v = 0 is the image's top row
        if tangents is not None:
            t = tangents[:, :3] @ lin.T
            t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
            tangents = np.concatenate([t, np.where(tangents[:, 3:] < 0, -1.0, 1.0) * np.sign(det or 1.0)], axis=1)
        if det < 0:  # a mirroring transform turns counter-clockwise into clockwise
            faces = faces[:, [0, 2, 1]]
        material = int(prim.get("material", -1))
        if material >= len(self.gltf.get("materials", [])):
            raise self.error(f"{what}: material {material} is not defined")
        return Part(verts, faces, normals, uvs, tangents, np.full(faces.shape[0], material, dtype=np.int64))

    # -- materials --------------------------------------------------------------------------
    def image(self, index: int) -> TextureRef:
        if index not in self._images:
            img = self.gltf["images"][index]
            label = f"{self.path}: images[{index}]"
            if "uri" in img:
                data, p = self._uri(img["uri"], f"image {index}")
                ref = TextureRef(label=label, data=data) if data is not None else TextureRef(label=str(p), path=p)
            elif "bufferView" in img:
                view, _ = self.view(img["bufferView"])
                ref = TextureRef(label=label, data=bytes(view))
            else:
                raise self.error(f"image {index} has neither uri nor bufferView")
            self._images[index] = ref
        return self._images[index]

    def texture(self, info: dict[str, Any] | None, what: str, notes: list[str]) -> TextureRef | None:
        """The texture a material's ``textureInfo`` refers to, with its sampler's wrap mode."""
        if info is None:
            return None
        if int(info.get("texCoord", 0)) != 0:
            notes.append(f"{what} ignored: it uses TEXCOORD_{info['texCoord']}, only TEXCOORD_0 is read")
            return None
        if "KHR_texture_transform" in info.get("extensions", {}):
            notes.append(f"{what}: KHR_texture_transform ignored")
        tex = self.gltf["textures"][info["index"]]
        source = tex.get("source")
        if source is None:  # EXT_texture_webp and the like name their image in an extension
            source = next((e["source"] for e in tex.get("extensions", {}).values()
                           if isinstance(e, dict) and "source" in e), None)
        if source is None:
            notes.append(f"{what} ignored: its texture has no image")
            return None
        sampler = self.gltf["samplers"][tex["sampler"]] if "sampler" in tex else {}
        wrap = {int(sampler.get("wrapS", _REPEAT)), int(sampler.get("wrapT", _REPEAT))}
        mode = "clamp" if wrap == {_CLAMP} else "wrap"
        if _MIRROR in wrap:
            notes.append(f"{what}: mirrored repeat is looked up as repeat")
        elif len(wrap) > 1:
            notes.append(f"{what}: clamp on one axis and repeat on the other is looked up as repeat")
        ref = self.image(int(source))
        return TextureRef(label=ref.label, path=ref.path, data=ref.data, mode=mode)

    def material(self, index: int) -> ImportedMaterial:
        """Map glTF material ``index`` onto a registry type (table in ``docs/scenes.md``)."""
        m = self.gltf["materials"][index]
        name = m.get("name") or f"material{index}"
        notes: list[str] = []
        pbr = m.get("pbrMetallicRoughness", {})
        ext = m.get("extensions", {})
        color = clamp_unit(pbr.get("baseColorFactor", (1, 1, 1, 1))[:3], "baseColorFactor", notes)
        metallic, roughness = _unit(pbr.get("metallicFactor", 1.0)), _unit(pbr.get("roughnessFactor", 1.0))
        strength = float(ext.get("KHR_materials_emissive_strength", {}).get("emissiveStrength", 1.0))
        emission = tuple(max(float(c), 0.0) * strength for c in m.get("emissiveFactor", (0, 0, 0)))
        emissive = max(emission) > 0
        normal = self.texture(m.get("normalTexture"), "normalTexture", notes)
        if normal is not None and float(m["normalTexture"].get("scale", 1.0)) != 1.0:
            notes.append(f"normalTexture scale {m['normalTexture']['scale']:g} ignored (used as 1)")
        if m.get("alphaMode", "OPAQUE") != "OPAQUE":
            notes.append(f"alphaMode {keyword(m['alphaMode'])} is not supported: rendered opaque")
        handled = {"KHR_materials_emissive_strength"}
        textures: dict[str, TextureRef | None] = {"normal": normal}
        transmission = float(ext.get("KHR_materials_transmission", {}).get("transmissionFactor", 0.0))
        ior = float(ext.get("KHR_materials_ior", {}).get("ior", 1.5))

        if "KHR_materials_unlit" in ext:
            handled.add("KHR_materials_unlit")
            type_name, params = "emitter", {"emission": color}
            textures = {"emission": self.texture(pbr.get("baseColorTexture"), "baseColorTexture", notes)}
            notes.append("KHR_materials_unlit: rendered as an emitter of its base colour")
        elif transmission > 0:
            handled |= {"KHR_materials_transmission", "KHR_materials_ior"}
            if not ior >= 1.0:
                notes.append(f"ior {ior:g} unusable: ior 1.5")
                ior = 1.5
            if roughness <= _SMOOTH_ROUGHNESS:
                type_name, params = "dielectric", {"ior": ior, "color": color}
            else:
                type_name, params = "rough_dielectric", {"ior": ior, "color": color, "roughness": roughness}
            if transmission < 1:
                notes.append(f"transmissionFactor {transmission:g}: rendered fully transmissive")
            ignored = [k for k, present in (("transmissionTexture",
                                             "transmissionTexture" in ext["KHR_materials_transmission"]),
                                            ("baseColorTexture", "baseColorTexture" in pbr),
                                            ("metallicRoughnessTexture", "metallicRoughnessTexture" in pbr),
                                            # (the default metallicFactor of 1 is not an intent)
                                            (f"metallicFactor {metallic:g}", "metallicFactor" in pbr and metallic > 0),
                                            ("emission", emissive)) if present]
            if ignored:
                notes.append(f"{', '.join(ignored)} ignored on glass")
        elif "KHR_materials_pbrSpecularGlossiness" in ext:
            handled.add("KHR_materials_pbrSpecularGlossiness")
            sg = ext["KHR_materials_pbrSpecularGlossiness"]
            diffuse = clamp_unit(sg.get("diffuseFactor", (1, 1, 1, 1))[:3], "diffuseFactor", notes)
            type_name = "pbr"
            params = {"color": diffuse, "metallic": 0.0, "roughness": 1.0 - _unit(sg.get("glossinessFactor", 1.0)),
                      "emission": emission}
            textures["base_color"] = self.texture(sg.get("diffuseTexture"), "diffuseTexture", notes)
            notes.append("KHR_materials_pbrSpecularGlossiness approximated: metallic 0, roughness = "
                         "1 - glossiness; the specular colour and specularGlossinessTexture are ignored")
        else:
            type_name = "pbr"
            params = {"color": color, "metallic": metallic, "roughness": roughness, "emission": emission}
            textures["base_color"] = self.texture(pbr.get("baseColorTexture"), "baseColorTexture", notes)
            textures["roughness_metallic"] = self.texture(pbr.get("metallicRoughnessTexture"),
                                                          "metallicRoughnessTexture", notes)
            if "KHR_materials_ior" in ext:
                handled.add("KHR_materials_ior")
                if ior != 1.5:
                    notes.append(f"ior {ior:g} ignored: the pbr model's dielectric F0 is 0.04 (ior 1.5)")
        if emissive and type_name == "pbr":
            textures["emission"] = self.texture(m.get("emissiveTexture"), "emissiveTexture", notes)
        elif emissive and type_name == "emitter":
            notes.append("emissiveFactor ignored: an unlit material emits its base colour")
        notes.extend(f"{keyword(e)} ignored" for e in ext if e not in handled)
        return ImportedMaterial(name=name, type=type_name, params=params,
                                textures={k: v for k, v in textures.items() if v is not None}, notes=tuple(notes))


def read_gltf(path: Path, limits: Limits | None = None) -> tuple[list[Part], list[ImportedMaterial], list[str]]:
    """Parts (one per triangle primitive per node, in world coordinates), the file's materials
    (by glTF index; parts use -1 for none), and notes on ignored features. Raises
    :class:`SceneError` naming ``path`` when the file is malformed."""
    try:
        with guarded(path, SceneError, "malformed glTF"):
            try:
                r = _Reader(path, limits or DEFAULT_LIMITS)
                parts = r.parts()
                materials = [r.material(i) for i in range(len(r.gltf.get("materials", [])))]
            except KeyError as e:
                raise SceneError(f"malformed glTF: missing key {short(str(e.args[0] if e.args else ''))}",
                                 path) from None
    except RecursionError:
        raise SceneError("malformed glTF: the JSON nests too deeply", path) from None
    return parts, materials, r.notes
