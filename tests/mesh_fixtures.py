"""Small mesh files written by hand for the import tests: glTF / GLB and OBJ + MTL."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from torchpt.io.images import write_image

FLOAT, UINT16, UINT8 = 5126, 5123, 5121


def write_png(path: Path, rgb) -> Path:
    """An 8-bit PNG of the (H, W, 3) values in [0, 1]."""
    write_image(path, np.asarray(rgb, dtype=np.float32))
    return path


class GltfWriter:
    """Builds a glTF document and its binary buffer, accessor by accessor."""

    def __init__(self) -> None:
        self.bin = bytearray()
        self.doc: dict = {"asset": {"version": "2.0"}, "buffers": [], "bufferViews": [], "accessors": [],
                          "meshes": [], "nodes": [], "scenes": [{"nodes": []}], "scene": 0}

    def view(self, data: bytes, stride: int | None = None) -> int:
        self.bin.extend(b"\0" * ((-len(self.bin)) % 4))
        v = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)}
        if stride:
            v["byteStride"] = stride
        self.bin.extend(data)
        self.doc["bufferViews"].append(v)
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, array, ctype: int = FLOAT, kind: str | None = None, normalized: bool = False) -> int:
        a = np.asarray(array)
        width = 1 if a.ndim == 1 else a.shape[1]
        kind = kind or {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}[width]
        dtype = {FLOAT: "<f4", UINT16: "<u2", UINT8: "<u1"}[ctype]
        acc = {"bufferView": self.view(a.astype(dtype).tobytes()), "componentType": ctype, "count": int(a.shape[0]),
               "type": kind}
        if normalized:
            acc["normalized"] = True
        if kind == "VEC3" and ctype == FLOAT:
            acc["min"], acc["max"] = a.min(0).tolist(), a.max(0).tolist()
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def add(self, key: str, item: dict) -> int:
        self.doc.setdefault(key, []).append(item)
        return len(self.doc[key]) - 1

    def save(self, path: Path, glb: bool = False) -> Path:
        doc = dict(self.doc)
        if glb:
            doc["buffers"] = [{"byteLength": len(self.bin)}]
            js = json.dumps(doc).encode()
            js += b" " * ((-len(js)) % 4)
            body = bytes(self.bin) + b"\0" * ((-len(self.bin)) % 4)
            chunks = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(body), 0x004E4942) + body
            path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(chunks)) + chunks)
        else:
            bin_path = path.with_suffix(".bin")
            bin_path.write_bytes(bytes(self.bin))
            doc["buffers"] = [{"uri": bin_path.name, "byteLength": len(self.bin)}]
            path.write_text(json.dumps(doc, indent=1))
        return path


#: The unit quad in the xy plane, counter-clockwise seen from +z.
QUAD = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64)


def textured_gltf(folder: Path, glb: bool = False, name: str = "model") -> Path:
    """A two-node glTF: a textured pbr quad under a parent TRS node and a child matrix node,
    and a glass triangle at the root. Images: ``base.png`` (1 x 2: red top row, blue bottom
    row) as a file (or embedded in the GLB) and an embedded metallic-roughness image."""
    red_blue = [[[1, 0, 0]], [[0, 0, 1]]]
    base = write_png(folder / "base.png", red_blue)
    rm = write_png(folder / "rm_src.png", [[[0, 0.5, 1.0]]])
    w = GltfWriter()
    uv = np.stack([QUAD[:, 0], 1.0 - QUAD[:, 1]], 1)  # glTF: v = 0 is the image's top row
    quad = {"attributes": {"POSITION": w.accessor(QUAD), "NORMAL": w.accessor(np.tile([0, 0, 1.0], (4, 1))),
                           "TEXCOORD_0": w.accessor(uv), "TANGENT": w.accessor(np.tile([1, 0, 0, 1.0], (4, 1)))},
            "indices": w.accessor(np.array([0, 1, 2, 0, 2, 3]), UINT16), "material": 0}
    tri = {"attributes": {"POSITION": w.accessor(np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1.0]]))}, "material": 1}
    if glb:
        base_image = {"bufferView": w.view(base.read_bytes()), "mimeType": "image/png", "name": "base"}
    else:
        base_image = {"uri": "base.png"}
    w.add("images", base_image)
    w.add("images", {"bufferView": w.view(rm.read_bytes()), "mimeType": "image/png"})
    w.add("samplers", {"wrapS": 33071, "wrapT": 33071})
    w.add("textures", {"source": 0, "sampler": 0})
    w.add("textures", {"source": 1})
    w.add("materials", {"name": "painted",
                        "pbrMetallicRoughness": {"baseColorFactor": [1, 0.5, 0.25, 1], "metallicFactor": 0.3,
                                                 "roughnessFactor": 0.6, "baseColorTexture": {"index": 0},
                                                 "metallicRoughnessTexture": {"index": 1}},
                        "normalTexture": {"index": 1}, "emissiveFactor": [1, 0.5, 0],
                        "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 4}}})
    w.add("materials", {"name": "glass", "pbrMetallicRoughness": {"baseColorFactor": [0.9, 1, 0.9, 1],
                                                                  "roughnessFactor": 0},
                        "extensions": {"KHR_materials_transmission": {"transmissionFactor": 1},
                                       "KHR_materials_ior": {"ior": 1.33}}})
    w.doc["extensionsUsed"] = ["KHR_materials_emissive_strength", "KHR_materials_transmission", "KHR_materials_ior"]
    w.add("meshes", {"primitives": [quad]})
    w.add("meshes", {"primitives": [tri]})
    s45 = float(np.sqrt(0.5))
    w.add("nodes", {"translation": [10, 0, 0], "rotation": [0, 0, s45, s45], "scale": [2, 2, 2], "children": [1]})
    w.add("nodes", {"matrix": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 5, 1], "mesh": 0})
    w.add("nodes", {"mesh": 1})
    w.doc["scenes"][0]["nodes"] = [0, 2]
    return w.save(folder / (name + (".glb" if glb else ".gltf")), glb=glb)


def quad_obj(folder: Path, mtl: str | None, name: str = "quads", extra: str = "") -> Path:
    """Three unit quads facing +z: x in [0, 1] under ``usemtl red``, x in [1, 2] under
    ``usemtl shiny``, and above the first (y in [1, 2]) one before any ``usemtl`` (so
    without a material). ``mtl`` is the library's text (None: no library file)."""
    if mtl is not None:
        (folder / f"{name}.mtl").write_text(mtl)
    obj = (f"mtllib {name}.mtl\n"
           "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nv 2 1 0\nv 0 2 0\nv 1 2 0\n"
           "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
           "vn 0 0 1\n"
           "f 4/1/1 3/2/1 8/3/1 7/4/1\n"
           "usemtl red\nf 1/1/1 2/2/1 3/3/1 4/4/1\n"
           "usemtl shiny\nf 2/1/1 5/2/1 6/3/1 3/4/1\n" + extra)
    p = folder / f"{name}.obj"
    p.write_text(obj)
    return p
