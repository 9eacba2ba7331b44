"""Mutation families of hostile input, for tests/test_input_fuzz.py: what a careless or
malicious user hands a renderer, beyond the typos of hand-edited files.

Text families (``HOSTILE_TEXT``), each a function (rng draw, text) -> bytes: deep nesting,
recursive and exploding aliases, huge numbers, YAML tags, binary garbage, Unicode line
separators. File families: mesh files whose headers declare giant sizes, images whose
header declares a giant size, textures of extreme texel values. Every file a scene
*names* carries :data:`SECRET` as a line of its own, so a test can assert that no
message or warning ever quotes it.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

#: Planted in every named file; it must never reach a message.
SECRET = "SECRET_TOKEN=hunter2-k9"
SECRET_PARTS = ("hunter2", "SECRET_TOKEN")


def laughs(levels: int, indent: str = "") -> str:
    """A "billion laughs": ``levels`` mappings of aliases, each 10 of the level below."""
    out = f"{indent}lol0: &a0 [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n"
    for i in range(1, levels + 1):
        out += f"{indent}lol{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]\n"
    return out


def _value_lines(lines: list[str]) -> list[int]:
    return [i for i, ln in enumerate(lines) if ":" in ln and not ln.lstrip().startswith(("#", "//"))
            and ln.split(":", 1)[1].strip()] or [0]


def _set_value(lines: list[str], i: int, value: str) -> None:
    key = lines[i].split(":", 1)[0] if ":" in lines[i] else lines[i]
    lines[i] = f"{key}: {value}"


def nesting(draw, text: str) -> bytes:
    lines = text.splitlines()
    i = draw(_value_lines(lines))
    n = draw([70, 1000, 50_000])
    if draw([True, False]):
        _set_value(lines, i, "[" * n + "]" * n)
    else:  # block nesting: a mapping n deep
        indent = len(lines[i]) - len(lines[i].lstrip())
        key = lines[i].split(":", 1)[0]
        lines[i] = key + ":\n" + "".join(" " * (indent + 2 * (k + 1)) + "k:\n" for k in range(min(n, 2000)))
        lines[i] += " " * (indent + 2 * (min(n, 2000) + 1)) + "k: 1"
    return ("\n".join(lines) + "\n").encode()


def aliases(draw, text: str) -> bytes:
    lines = text.splitlines()
    i = draw(_value_lines(lines))
    kind = draw(["recursive_seq", "recursive_map", "laughs", "undefined"])
    if kind == "recursive_seq":
        _set_value(lines, i, "&r [1, *r, 1]")
    elif kind == "recursive_map":
        _set_value(lines, i, "&r {a: *r}")
    elif kind == "undefined":
        _set_value(lines, i, "*nowhere")
    else:
        indent = " " * (len(lines[i]) - len(lines[i].lstrip()))
        block = laughs(draw([6, 9, 12]), indent)
        lines.insert(i, block.rstrip("\n"))
        _set_value(lines, i + 1, f"*a{draw([3, 6])}")
    return ("\n".join(lines) + "\n").encode()


HUGE = ["1" + "0" * 400, "1" + "0" * 5000, "9" * 100_000, "-" + "1" * 4301, "1.0e+400", "-1.0e+400", "1e400",
        "1.0e-400", "0x" + "f" * 500, "18446744073709551617", ".inf", "-.inf", ".nan"]


def huge_numbers(draw, text: str) -> bytes:
    lines = text.splitlines()
    if draw([True, False]) and any(ch.isdigit() for ch in text):
        # a number in place (works for .txt too: its values are space separated)
        cand = [i for i, ln in enumerate(lines) if any(t.lstrip("-.").replace(".", "").isdigit() for t in ln.split())]
        i = draw(cand or [0])
        toks = lines[i].split(" ")
        nums = [k for k, t in enumerate(toks) if t.strip("[],").lstrip("-.").replace(".", "").isdigit()] or [0]
        k = draw(nums)
        toks[k] = toks[k].replace(toks[k].strip("[],"), draw(HUGE)) if toks[k].strip("[],") else draw(HUGE)
        lines[i] = " ".join(toks)
    else:
        _set_value(lines, draw(_value_lines(lines)), draw(HUGE))
    return ("\n".join(lines) + "\n").encode()


TAGS = ["!!python/object/apply:os.system ['touch pwned']", "!!python/name:os.system", "!!python/tuple [1, 2]",
        "!!binary aGVsbG8=", "!custom 3", "!!set {a, b}", "!!omap [a: 1]", "!!timestamp 2001-12-14", "!!str 3",
        "!!float 0.5", "!!int 3"]


def tags(draw, text: str) -> bytes:
    lines = text.splitlines()
    _set_value(lines, draw(_value_lines(lines)), draw(TAGS))
    return ("\n".join(lines) + "\n").encode()


def binary(draw, text: str) -> bytes:
    data = text.encode()
    garbage = draw([b"\x00", b"\xff\xfe", b"\x80abc", b"\xc3\x28", b"\x00" * 64, bytes(range(256)),
                    b"\xef\xbb\xbf", b"\x1b[31m"])
    where = draw([0, len(data) // 3, len(data) // 2, len(data)])
    if draw([True, False, False]):
        return garbage * 8  # the whole file
    return data[:where] + garbage + data[where:]


SEPARATORS = ["\x0c", "\x0b", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029", "\r", "\r\n", "\x00"]


def separators(draw, text: str) -> bytes:
    lines = text.splitlines()
    for _ in range(draw([1, 2, 3])):
        i = draw(range(len(lines)))
        pos = draw([0, len(lines[i]) // 2, len(lines[i])])
        lines[i] = lines[i][:pos] + draw(SEPARATORS) + lines[i][pos:]
    return ("\n".join(lines) + "\n").encode("utf-8")


#: name -> mutation (draw, text) -> bytes; ``draw(options)`` picks one of a list (or range).
HOSTILE_TEXT = {"nesting": nesting, "aliases": aliases, "huge_numbers": huge_numbers, "tags": tags,
                "binary": binary, "separators": separators}


# -- files with giant declared sizes ----------------------------------------------------------------
def giant_stl(folder: Path, consistent: bool) -> Path:
    """A binary STL whose header claims 50M triangles (``consistent``: and only 1000
    triangles past a lowered limit, sized to match)."""
    p = folder / "giant.stl"
    count = 1000 if consistent else 50_000_000
    body = b"\0" * (50 * count) if consistent else b"\0" * 500
    p.write_bytes((SECRET.encode() + b" " * 80)[:80] + struct.pack("<I", count) + body)
    return p


def giant_ply(folder: Path) -> Path:
    p = folder / "giant.ply"
    p.write_text(f"ply\nformat binary_little_endian 1.0\ncomment {SECRET}\nelement vertex 3\nproperty float x\n"
                 "property float y\nproperty float z\nelement face 50000000\n"
                 "property list uchar int vertex_indices\nend_header\n")
    return p


def giant_obj(folder: Path, faces: int) -> Path:
    p = folder / "giant.obj"
    p.write_text(f"# {SECRET}\nv 0 0 0\nv 1 0 0\nv 0 1 0\n{SECRET}\n" + "f 1 2 3\n" * faces)
    return p


def giant_gltf(folder: Path) -> Path:
    import json

    import base64

    data = "data:application/octet-stream;base64," + base64.b64encode(
        np.float32([0, 0, 0, 1, 0, 0, 0, 1, 0]).tobytes()).decode()
    doc = {"asset": {"version": "2.0", "generator": SECRET}, "buffers": [{"byteLength": 36, "uri": data}],
           "bufferViews": [{"buffer": 0, "byteLength": 36}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3"},
                         {"bufferView": 0, "componentType": 5125, "count": 150_000_000, "type": "SCALAR"}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
           "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}]}
    p = folder / "giant.gltf"
    p.write_text(json.dumps(doc))
    return p


def giant_png(folder: Path, width: int = 30000, height: int = 30000) -> Path:
    """A PNG whose IHDR declares ``width`` x ``height`` RGB with a valid CRC, and no pixel data."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    text = chunk(b"tEXt", b"Comment\0" + SECRET.encode())
    p = folder / "giant.png"
    idat = chunk(b"IDAT", zlib.compress(b"\0" * 64))  # a start of the pixels; the reader opens it
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + text + idat + chunk(b"IEND", b""))
    return p


EXTREME_TEXELS = [1e38, 3.4e38, -1e38, 1e20, 65504.0, 1e-45, -1e-45, 0.0, 1.5]


def extreme_texture(path: Path, value: float, shape=(4, 4, 3)) -> Path:
    from torchpt.io.images import write_image

    img = np.full(shape, 0.5, np.float32)
    img[0, 0] = value
    img[-1, -1, 0] = value
    write_image(path, img)
    return path


def secret_mtl(folder: Path, name: str = "quads") -> None:
    """An MTL full of things torchpt must not echo, next to ``name``.obj."""
    (folder / f"{name}.mtl").write_text(f"{SECRET}\nnewmtl red\nKd 1 0 0\n{SECRET}\nKs {SECRET} 1 1\n"
                                        f"newmtl shiny\nKd 0.5 0.5 0.5\nmap_Kd -o {SECRET} 1 1 tex.png\n")
