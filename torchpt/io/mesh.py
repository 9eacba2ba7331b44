"""Triangle meshes from files: OBJ (+ MTL), glTF / GLB, PLY, STL, ... anything trimesh reads.

:func:`load_mesh` returns the mesh in its own coordinates as a :class:`MeshData`, with
per-face material ids and the file's materials (:mod:`torchpt.io.mtl`,
:mod:`torchpt.io.gltf`); scene loaders place it with their transform and choose the
scene's material or the file's (:class:`torchpt.io.imported.MeshImporter`).

glTF is read by :mod:`torchpt.io.gltf` (why not trimesh: see there). Everything else
goes through trimesh. Notes on trimesh (checked against trimesh 4.x / 5.x):

* We call ``trimesh.load(path, process=False)`` *without* ``force='mesh'``.
  ``force='mesh'`` goes through ``Scene.to_mesh()``, which deep-copies every
  geometry: that drops the cached per-vertex normals the file provided, and for a
  textured OBJ it deep-copies the material, which fails outright when Pillow is not
  installed. A multi-part file comes back as a ``trimesh.Scene``; we flatten it
  ourselves (each part under its scene-graph transform).
* ``process=False`` keeps the file's vertex order (no merging, no reordering).
  The OBJ reader still splits vertices by their distinct ``v/vt/vn`` combination,
  so ``V`` may exceed the number of ``v`` lines.
* Vertex normals: trimesh computes ``vertex_normals`` lazily from the faces when the
  file has none, so reading ``mesh.vertex_normals`` cannot tell the two apart. A file's
  own normals (OBJ ``vn``, PLY ``nx ny nz``, ...) are put into the mesh cache by the
  reader, so we keep normals only when ``'vertex_normals' in mesh._cache`` right
  after loading (before anything touches the lazy property).
* UVs come from ``mesh.visual.uv`` when the visual is a texture visual with one UV
  per vertex; OBJ convention (v = 0 is the bottom row of the image), kept as is.
* OBJ materials: trimesh groups the faces by ``usemtl`` name into one geometry per
  material, but reads only the first ``mtllib``, keeps few MTL statements and needs
  Pillow for textures. We read the libraries ourselves (:mod:`torchpt.io.mtl`) and
  hand trimesh, through its resolver, a library of bare ``newmtl`` names, so it never
  opens an image and each geometry's ``visual.material.name`` says which material
  its faces use. Faces under an undefined name come back without a material.
"""

from __future__ import annotations

import re
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchpt.errors import SceneError
from torchpt.geometry.primitives import valid_triangles
from torchpt.input_guard import guarded, line_of
from torchpt.io import gltf, mtl
from torchpt.io.imported import ImportedMaterial, Part
from torchpt.limits import DEFAULT_LIMITS, Limits, check_allocation, over_limit

GLTF_SUFFIXES = (".gltf", ".glb")


@dataclass(frozen=True)
class MeshData:
    """An indexed triangle mesh in object coordinates, with the file's materials.

    ``vertices`` (V, 3) float64; ``faces`` (F, 3) int64 indices into ``vertices``;
    ``normals`` (V, 3) float64 or ``None`` when the file has no vertex normals (rows
    of NaN where only some parts have them: those faces are shaded flat);
    ``uvs`` (V, 2) float64 or ``None`` when the file has no texture coordinates;
    ``tangents`` (V, 4) float64 (xyz, bitangent sign) or ``None`` (rows of NaN where
    missing: computed from the UVs there).

    ``material`` (F,) int64 indexes ``materials`` (-1: the file gives the face no
    material; ``default_material`` then applies unless the scene gives one), or
    ``None`` for formats without materials. ``dropped`` counts the degenerate
    triangles removed at load. ``material_errors`` (reasons the file's materials
    cannot be used, e.g. a missing MTL library) and ``material_warnings`` (things
    ignored) only matter when the scene uses the file's materials.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    normals: torch.Tensor | None = None
    uvs: torch.Tensor | None = None
    tangents: torch.Tensor | None = None
    material: torch.Tensor | None = None
    materials: tuple[ImportedMaterial, ...] = ()
    default_material: ImportedMaterial | None = None
    path: Path | None = None
    dropped: int = 0
    material_errors: tuple[str, ...] = ()
    material_warnings: tuple[str, ...] = ()

    @property
    def num_triangles(self) -> int:
        return int(self.faces.shape[0])


def _trimesh_part(mesh, transform: np.ndarray | None, material: int) -> Part:
    """A :class:`Part` of one trimesh.Trimesh under ``transform`` (4, 4) or None."""
    # Read the cache flag first: touching mesh.vertex_normals would synthesise normals.
    has_normals = "vertex_normals" in mesh._cache
    v = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    n = np.asarray(mesh.vertex_normals, dtype=np.float64).reshape(-1, 3) if has_normals else None
    uv = None
    visual = getattr(mesh, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "texture":
        raw = getattr(visual, "uv", None)
        if raw is not None:
            raw = np.asarray(raw, dtype=np.float64)
            if raw.ndim == 2 and raw.shape[0] == v.shape[0] and raw.shape[1] >= 2:
                uv = raw[:, :2].copy()
    if n is not None and n.shape != v.shape:
        n = None
    if transform is not None and not np.allclose(transform, np.eye(4)):
        v = v @ transform[:3, :3].T + transform[:3, 3]
        if n is not None:
            n = n @ np.linalg.inv(transform[:3, :3])  # inverse transpose, row vectors
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    return Part(v, f, n, uv, None, np.full(f.shape[0], material, dtype=np.int64))


# OBJ statements that cannot be right, usually because the file was cut off: a vertex
# with fewer than 3 coordinates, a face with fewer than 3 corners. trimesh would
# silently drop such a face, and fail with a bare reshape error on such a vertex.
_SHORT_OBJ_LINE = re.compile(rb"^[ \t]*(v|f)(?:[ \t]+[^ \t\r\n]+){0,2}[ \t]*\r?$", re.MULTILINE)


#: Bytes a triangle costs while it is read and packed (trimesh's arrays, torchpt's copies,
#: the BVH): what the memory check multiplies a declared face count by.
BYTES_PER_TRIANGLE = 400
_FACE_LINE = re.compile(rb"^[ \t]*f[ \t]", re.MULTILINE)


def _check_triangles(path: Path, count: int, limits: Limits, how: str) -> None:
    """Refuse ``count`` triangles (``how``: where the number comes from) past the limit or
    the memory this process may still use, before any is read."""
    if count > limits.max_triangles:
        raise SceneError(f"cannot read mesh: {over_limit(f'the number of triangles ({how})', count, limits.max_triangles, 'max_triangles')}", path)
    check_allocation(count * BYTES_PER_TRIANGLE, f"cannot read mesh: its {count} triangles ({how})", str(path))


def _scan_obj(path: Path, limits: Limits = DEFAULT_LIMITS) -> tuple[list[Path], set[str]]:
    """The MTL files an OBJ names (``mtllib``) and the material names its faces use
    (``usemtl``). Raises :class:`SceneError` (file and line) on a truncated statement, on
    bytes that are not UTF-8 text (a binary file) and on more faces than the limits allow."""
    data = path.read_bytes()
    nul = data.find(b"\0")
    if nul >= 0:
        raise SceneError("cannot read mesh: not a text OBJ file (it holds a NUL byte: a binary file?)", path,
                         line_of(data, nul))
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"cannot read mesh: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}; "
                         "a binary file, or text in another encoding?)", path, line_of(data, e.start)) from None
    _check_triangles(path, len(_FACE_LINE.findall(data)), limits, "face statements")
    bad = _SHORT_OBJ_LINE.search(data)
    if bad is not None:
        what = "a vertex needs 3 coordinates" if bad.group(1) == b"v" else "a face needs at least 3 corners"
        raise SceneError(f"cannot read mesh: {what} (truncated file?)", path, line_of(data, bad.start()))
    libs: list[Path] = []
    for m in re.finditer(rb"^[ \t]*mtllib[ \t]+([^\r\n]+)", data, re.MULTILINE):
        rest = m.group(1).decode("utf-8", "replace").strip()
        # One name that may hold spaces, or several names separated by spaces.
        names = [rest] if (path.parent / rest).is_file() else rest.split()
        libs.extend(p if p.is_absolute() else path.parent / p for p in map(Path, names))
    used = {m.group(1).decode("utf-8", "replace").strip()
            for m in re.finditer(rb"^[ \t]*usemtl[ \t]+([^\r\n]+)", data, re.MULTILINE)}
    return libs, used


def _names_resolver(path: Path, names: list[str]):
    """A trimesh resolver that answers every ``.mtl`` request with bare ``newmtl`` lines."""
    from trimesh.resolvers import FilePathResolver

    library = "".join(f"newmtl {n}\n" for n in names).encode("utf-8")

    class NamesOnly(FilePathResolver):
        def get(self, name: str) -> bytes:
            if str(name).lower().endswith(".mtl"):
                return library
            return super().get(name)

    return NamesOnly(str(path))


def _material_name(geom, names: set[str]) -> str | None:
    """The ``usemtl`` name of one trimesh geometry from an OBJ, or None."""
    from trimesh.visual.texture import TextureVisuals

    visual = getattr(geom, "visual", None)
    if not isinstance(visual, TextureVisuals):
        return None
    mat = getattr(visual, "material", None)
    name = getattr(mat, "name", None)
    # The resolver's materials carry no image; trimesh's placeholder material (for UVs
    # without usemtl) carries a one-pixel image.
    if name in names and getattr(mat, "image", None) is None:
        return name
    return None


def _check_stl(path: Path, limits: Limits) -> None:
    """A binary STL's header declares its triangle count: check it against the file's size
    and the limits before trimesh allocates for it. (An ASCII STL starts with ``solid``
    and has no count.)"""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
    if len(head) < 84:
        if head.lstrip().startswith(b"solid"):
            return
        raise SceneError(f"cannot read mesh: {size} bytes is too short for a binary STL (80-byte header "
                         "and a triangle count) and the file is not ASCII STL", path)
    count = struct.unpack_from("<I", head, 80)[0]
    if size == 84 + 50 * count:
        _check_triangles(path, count, limits, "declared in the binary STL header")
        return
    if head.lstrip().startswith(b"solid"):
        return  # ASCII
    raise SceneError(f"cannot read mesh: the binary STL header declares {count} triangles "
                     f"({84 + 50 * count} bytes), the file has {size} bytes (truncated, or not an STL file)", path)


def _ply_header(path: Path) -> tuple[list[str], dict[str, int]]:
    """The header lines of a PLY file and its element counts (``{'vertex': n, 'face': m}``)."""
    with open(path, "rb") as f:
        header = []
        for raw in f:
            line = raw.decode("ascii", "replace").strip()
            header.append(line)
            if line == "end_header" or len(header) > 10_000:
                break
    counts = {}
    for h in header:
        tok = h.split()
        if len(tok) == 3 and tok[0] == "element" and tok[2].isdigit() and len(tok[2]) <= 18:
            counts[tok[1]] = int(tok[2])
    return header, counts


def _read_trimesh(path: Path, limits: Limits = DEFAULT_LIMITS) -> tuple[list[Part], list[ImportedMaterial],
                                                                        ImportedMaterial | None, list[str], list[str]]:
    """Parts, materials, default material, material errors and warnings of a non-glTF file."""
    import trimesh  # heavy import, only when a scene has meshes

    suffix = path.suffix.lower()
    if suffix == ".stl":
        _check_stl(path, limits)
    elif suffix == ".ply":
        _check_triangles(path, _ply_header(path)[1].get("face", 0), limits, "declared in the PLY header")

    materials: list[ImportedMaterial] = []
    index: dict[str, int] = {}
    errors: list[str] = []
    notes: list[str] = []
    default = None
    kwargs = {}
    if path.suffix.lower() == ".obj":
        libs, used = _scan_obj(path, limits)
        found, errors = mtl.read_libraries(libs)
        materials = list(found.values())
        index = {name: k for k, name in enumerate(found)}
        undefined = sorted(used - set(found))
        if undefined and not errors:
            notes.append(f"usemtl {', '.join(map(repr, undefined))} not defined in "
                         f"{', '.join(p.name for p in libs) or 'any mtllib'}: those faces get the default material")
        default = mtl.DEFAULT_MATERIAL
        kwargs["resolver"] = _names_resolver(path, list(found))

    def material_of(geom) -> int:
        name = _material_name(geom, set(index))
        return -1 if name is None else index[name]

    parts = []
    try:  # trimesh raises many types (ValueError, IndexError, KeyError, ...), some lazily
        loaded = trimesh.load(str(path), process=False, **kwargs)
        if isinstance(loaded, trimesh.Trimesh):
            parts.append(_trimesh_part(loaded, None, material_of(loaded)))
        elif isinstance(loaded, trimesh.Scene):
            for node in loaded.graph.nodes_geometry:
                transform, geom_name = loaded.graph[node]
                geom = loaded.geometry.get(geom_name)
                if isinstance(geom, trimesh.Trimesh):
                    parts.append(_trimesh_part(geom, np.asarray(transform, dtype=np.float64), material_of(geom)))
    except Exception as e:
        # trimesh's messages may quote the file (a mesh the scene merely names): give the
        # exception's type and what was expected, never its text.
        raise SceneError(f"cannot read mesh: the file is not a valid {suffix.lstrip('.').upper() or 'mesh'} file "
                         f"({type(e).__name__} in the reader)", path) from None
    if not isinstance(loaded, (trimesh.Trimesh, trimesh.Scene)):
        raise SceneError(f"cannot read mesh: the file holds a {type(loaded).__name__}, "
                         "not a triangle mesh", path)
    if path.suffix.lower() == ".ply":
        _check_ply(path, sum(p.faces.shape[0] for p in parts))
    return parts, materials, default, errors, notes


def _check_ply(path: Path, triangles: int) -> None:
    """Raise :class:`SceneError` when a PLY holds less than its header declares.

    trimesh checks the length of binary PLY files but reads a cut-off ASCII one
    without complaint, returning the faces it found.
    """
    header, counts = _ply_header(path)
    body = None
    if any(h.startswith("format ascii") for h in header):
        data = path.read_bytes()
        end = data.find(b"end_header")
        body = data[data.find(b"\n", end) + 1:] if end >= 0 else b""
    declared = counts.get("face", 0)
    if body is not None:
        lines = sum(1 for ln in body.splitlines() if ln.strip())
        if lines < sum(counts.values()):
            raise SceneError(f"cannot read mesh: the PLY header declares {sum(counts.values())} element lines, "
                             f"the file has {lines} (truncated file?)", path)
    if triangles < declared:
        raise SceneError(f"cannot read mesh: the PLY header declares {declared} faces, {triangles} triangles "
                         "were read (truncated file?)", path)


def _concatenate(parts: list[Part], width: dict[str, int], fill: dict[str, float]) -> dict[str, np.ndarray | None]:
    """Stack the parts' attributes; a part without an attribute others have gets ``fill`` rows."""
    out: dict[str, np.ndarray | None] = {}
    for key, w in width.items():
        arrays = [getattr(p, key) for p in parts]
        if all(a is None for a in arrays):
            out[key] = None
            continue
        out[key] = np.concatenate([a if a is not None else np.full((p.vertices.shape[0], w), fill[key])
                                   for a, p in zip(arrays, parts)])
    return out


def load_mesh(path: str | Path, limits: Limits | None = None) -> MeshData:
    """Read a triangle mesh and its materials. Raises :class:`SceneError` naming ``path``
    when the file is missing, unreadable or malformed, or has no usable triangles.

    Degenerate triangles (zero area, or a non-finite vertex) are dropped, with one
    warning naming the file and the count (``MeshData.dropped``).
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError("mesh file not found", path)
    with guarded(path, SceneError, "cannot read mesh"):
        return _load(path, limits or DEFAULT_LIMITS)


def _load(path: Path, limits: Limits) -> MeshData:
    if path.suffix.lower() in GLTF_SUFFIXES:
        parts, materials, notes = gltf.read_gltf(path, limits)
        default, errors = gltf.DEFAULT_MATERIAL, []
    else:
        parts, materials, default, errors, notes = _read_trimesh(path, limits)
    parts = [p for p in parts if p.faces.shape[0] > 0]
    if not parts:
        raise SceneError("cannot read mesh: the file contains no triangles", path)

    offsets = np.cumsum([0] + [p.vertices.shape[0] for p in parts[:-1]])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + off for p, off in zip(parts, offsets)])
    material = np.concatenate([p.material for p in parts])
    attrs = _concatenate(parts, {"normals": 3, "uvs": 2, "tangents": 4},
                         {"normals": np.nan, "uvs": 0.0, "tangents": np.nan})
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise SceneError("cannot read mesh: face indices out of range", path)

    keep = valid_triangles(torch.from_numpy(vertices[faces])).numpy()
    dropped = int((~keep).sum())
    if dropped == keep.shape[0]:
        raise SceneError(f"cannot read mesh: all {dropped} triangles are degenerate "
                         "(zero area or non-finite vertices)", path)
    if dropped:
        warnings.warn(f"{path}: dropped {dropped} degenerate triangle(s) (zero area or non-finite vertices)",
                      stacklevel=2)
        faces, material = faces[keep], material[keep]
    t = lambda a: None if a is None else torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    has_materials = bool(materials) or default is not None
    return MeshData(vertices=t(vertices), faces=t(faces), normals=t(attrs["normals"]), uvs=t(attrs["uvs"]),
                    tangents=t(attrs["tangents"]), material=t(material) if has_materials else None,
                    materials=tuple(materials), default_material=default, path=path, dropped=dropped,
                    material_errors=tuple(errors), material_warnings=tuple(notes))
