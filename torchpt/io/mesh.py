"""Triangle meshes from files (OBJ, PLY, STL, glTF, ... anything trimesh reads).

:func:`load_mesh` returns the mesh in its own coordinates as a :class:`MeshData`;
scene loaders place it with their transform.

Notes on trimesh (checked against trimesh 4.x / 5.x):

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
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torchpt.errors import SceneError


@dataclass(frozen=True)
class MeshData:
    """An indexed triangle mesh in object coordinates.

    ``vertices`` (V, 3) float64; ``faces`` (F, 3) int64 indices into ``vertices``;
    ``normals`` (V, 3) float64 or ``None`` when the file has no vertex normals;
    ``uvs`` (V, 2) float64 or ``None`` when the file has no texture coordinates.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    normals: torch.Tensor | None = None
    uvs: torch.Tensor | None = None

    @property
    def num_triangles(self) -> int:
        return int(self.faces.shape[0])


def _part(mesh, transform: np.ndarray | None):
    """(vertices, faces, normals | None, uvs | None) of one trimesh.Trimesh, as numpy."""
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
    return v, f, n, uv


def load_mesh(path: str | Path) -> MeshData:
    """Read a triangle mesh with trimesh. Raises :class:`SceneError` naming ``path``
    when the file is missing, unreadable, or has no triangles."""
    import trimesh  # heavy import, only when a scene has meshes

    path = Path(path)
    if not path.is_file():
        raise SceneError("mesh file not found", path)
    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as e:  # trimesh raises many types (ValueError, IndexError, KeyError, ...)
        raise SceneError(f"cannot read mesh: {type(e).__name__}: {e}", path) from None

    parts = []
    if isinstance(loaded, trimesh.Trimesh):
        parts.append(_part(loaded, None))
    elif isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry.get(geom_name)
            if isinstance(geom, trimesh.Trimesh):
                parts.append(_part(geom, np.asarray(transform, dtype=np.float64)))
    else:
        raise SceneError(f"cannot read mesh: the file holds a {type(loaded).__name__}, "
                         "not a triangle mesh", path)
    parts = [p for p in parts if p[1].shape[0] > 0]
    if not parts:
        raise SceneError("cannot read mesh: the file contains no triangles", path)

    offsets = np.cumsum([0] + [p[0].shape[0] for p in parts[:-1]])
    vertices = np.concatenate([p[0] for p in parts])
    faces = np.concatenate([p[1] + off for p, off in zip(parts, offsets)])
    normals = np.concatenate([p[2] for p in parts]) if all(p[2] is not None for p in parts) else None
    uvs = np.concatenate([p[3] for p in parts]) if all(p[3] is not None for p in parts) else None
    if not np.isfinite(vertices).all():
        raise SceneError("cannot read mesh: non-finite vertex coordinates", path)
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise SceneError("cannot read mesh: face indices out of range", path)
    t = lambda a: None if a is None else torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    return MeshData(vertices=t(vertices), faces=t(faces), normals=t(normals), uvs=t(uvs))
