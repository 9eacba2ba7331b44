"""Materials that come with a mesh file, and putting loaded meshes into a scene.

The mesh readers describe each material of a file (an OBJ's MTL library, a glTF's
``materials``) as an :class:`ImportedMaterial`: a registry type with its parameters,
textures by slot, and notes on whatever had to be approximated or was ignored. The
mapping tables are in ``docs/scenes.md``.

:class:`MeshImporter` adds loaded meshes to one :class:`~torchpt.scene_builder.SceneBuilder`,
either under the scene file's material or with the file's own materials. A file
material becomes a material-table row the first time a face uses it (once per scene,
however many objects share the file), and that is also when its single warning is
issued and its textures are read, so a mesh used under a scene material never
complains about textures it does not need.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from torchpt.errors import SceneError, TorchptError

if TYPE_CHECKING:  # pragma: no cover
    from torchpt.io.mesh import MeshData
    from torchpt.scene_builder import SceneBuilder


class Part(NamedTuple):
    """One piece of a file in the file's coordinates, as numpy: vertices (n, 3),
    faces (f, 3), normals (n, 3) | None, uvs (n, 2) | None, tangents (n, 4) | None,
    material (f,) int64 (-1 = none)."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None
    uvs: np.ndarray | None
    tangents: np.ndarray | None
    material: np.ndarray


@dataclass(frozen=True)
class TextureRef:
    """An image a material refers to: a file (``path``) or bytes embedded in the mesh file (``data``).

    ``label`` names it in messages (the path, or ``model.glb: images[2]``); ``mode`` is
    the lookup mode (``wrap`` or ``clamp``). With ``height_scale`` set the image is a
    height (bump) map, turned into a tangent-space normal map at load
    (:func:`torchpt.textures.height_to_normal`); ``channel`` then picks the channel
    that holds the height (``None``: the mean of R, G and B).
    """

    label: str
    path: Path | None = None
    data: bytes | None = None
    mode: str = "wrap"
    height_scale: float | None = None
    channel: int | None = None


@dataclass(frozen=True)
class ImportedMaterial:
    """One material of a mesh file, already mapped onto a registry type.

    ``type`` and ``params`` are what :meth:`SceneBuilder.add_material` takes;
    ``textures`` maps slots (``base_color``, ``normal``, ``roughness_metallic``,
    ``emission``) to images; ``notes`` say what was approximated or ignored (they
    become one warning when the material is used).
    """

    name: str
    type: str
    params: dict[str, Any]
    textures: dict[str, TextureRef] = field(default_factory=dict)
    notes: tuple[str, ...] = ()


def problem_in(e: SceneError, mesh_path) -> str:
    """The problem of ``e`` for a message about the mesh ``mesh_path``: without the path when
    it is the mesh itself, with it when it is another file (an MTL library, a texture)."""
    if e.path != str(mesh_path):
        return str(e)
    return e.problem if e.line is None else f"line {e.line}: {e.problem}"


def clamp_unit(rgb, what: str, notes: list[str]) -> tuple[float, float, float]:
    """``rgb`` clamped into [0, 1] (a reflectance), with a note when that changed it."""
    vals = tuple(float(x) for x in rgb)
    out = tuple(min(max(x, 0.0), 1.0) for x in vals)
    if out != vals:
        notes.append(f"{what} {' '.join(f'{x:g}' for x in vals)} clamped to [0, 1]")
    return out


class MeshImporter:
    """Adds meshes to one scene builder; shares file materials between the objects of the scene.

    Every mesh goes in with an ``instance_key`` naming its file, so a file the scene uses
    several times is stored once and instanced (see :meth:`SceneBuilder.add_mesh`).

    ``textures`` collects ``{material_id: {slot: source}}`` for the file materials
    added (the paths, or labels of embedded images), for ``scene.info['textures']``.
    """

    def __init__(self, builder: "SceneBuilder") -> None:
        self.builder = builder
        self.textures: dict[int, dict[str, Any]] = {}
        self._ids: dict[tuple[str, int], int] = {}  # (mesh file, material index or -1) -> id
        self._warned: set[tuple[str, str]] = set()

    def add(self, mesh: "MeshData", to_world: torch.Tensor | None, material: int | None, name: str,
            file_materials: bool = False) -> int:
        """Add ``mesh`` under ``to_world`` (4, 4); returns the number of triangles kept.

        Without ``file_materials`` every face gets the scene material ``material``.
        With it, faces get the file's own materials, and ``material`` (if not
        ``None``) covers the faces the file leaves without one; otherwise those get the
        format's default material (``mesh.default_material``). Raises
        :class:`SceneError` naming the mesh (or texture) file when the file's materials
        cannot be used, and ``ValueError`` for geometry problems (like ``add_mesh``), among
        them a singular ``to_world`` (a zero scale), which would flatten the mesh.
        """
        if to_world is not None and abs(float(torch.linalg.det(
                torch.as_tensor(to_world, dtype=torch.float64)[:3, :3]))) < 1e-300:
            raise ValueError("mesh transform is singular (a zero scale?)")
        if file_materials:
            face_material = self._face_materials(mesh, material)
        elif material is None:
            raise ValueError("a mesh needs a material")
        else:
            face_material = material
        self.builder.dropped_triangles += mesh.dropped
        # The same file in the scene again is the same geometry: the builder instances it
        # (a scene material per use replaces the faces' materials; file materials are keyed
        # by the material covering the faces the file leaves without one).
        key = ("mesh", str(mesh.path), "file", material) if file_materials else ("mesh", str(mesh.path), "scene")
        return self.builder.add_mesh(mesh.vertices, mesh.faces, to_world, face_material, normals=mesh.normals,
                                     uvs=mesh.uvs, tangents=mesh.tangents, name=name, instance_key=key)

    # -- file materials ---------------------------------------------------------------------
    def _face_materials(self, mesh: "MeshData", fallback: int | None) -> torch.Tensor:
        """(F,) material ids of the faces of ``mesh``, adding the file materials they use."""
        label = str(mesh.path)
        if mesh.material_errors:
            raise SceneError(mesh.material_errors[0], mesh.path)
        if not mesh.materials and fallback is None:
            raise SceneError("the file has no materials of its own; the scene must give one", mesh.path)
        for w in mesh.material_warnings:
            self._warn_once(label, f"{label}: {w}")
        per_face = mesh.material if mesh.material is not None else torch.full((mesh.num_triangles,), -1)
        used = sorted(set(per_face.tolist()))
        # ids[k + 1] is the id of file material k; ids[0] serves the faces without one.
        ids = torch.full((len(mesh.materials) + 1,), -1, dtype=torch.int64)
        for k in used:
            if k >= 0:
                ids[k + 1] = self._material_id(mesh, k, mesh.materials[k])
            elif fallback is not None:
                ids[0] = fallback
            else:
                ids[0] = self._material_id(mesh, -1, mesh.default_material)
        return ids[per_face + 1]

    def _material_id(self, mesh: "MeshData", index: int, m: ImportedMaterial) -> int:
        key = (str(mesh.path), index)
        if key in self._ids:
            return self._ids[key]
        b = self.builder
        label = str(mesh.path)
        try:
            mid = b.add_material(m.type, name=f"{mesh.path.name}:{m.name}", **m.params)
        except ValueError as e:  # the readers produce valid rows; keep the file in the message anyway
            raise SceneError(f"material {m.name!r}: {e}", mesh.path) from None
        notes = list(m.notes)
        if m.textures and mesh.uvs is None:
            notes.append("the mesh has no texture coordinates, so its textures are looked up at the "
                         "triangles' barycentrics")
        for slot, ref in m.textures.items():
            source = self._texture_source(mesh, m, ref, b.limits)
            tex_label = ref.label
            if ref.height_scale is not None:  # the converted map depends on the scale and channel
                tex_label += f" (height map as normals, scale {ref.height_scale:g}, channel {ref.channel})"
            try:
                b.set_texture(mid, slot, source, ref.mode, label=tex_label)
            except (TorchptError, ValueError) as e:
                raise SceneError(f"material {m.name!r}: cannot use texture {ref.label}: {e}", mesh.path) from None
            self.textures.setdefault(mid, {})[slot] = ref.path if ref.path is not None else ref.label
        if notes:
            self._warn_once(label, f"{label}: material {m.name!r} (as {m.type}): " + "; ".join(notes))
        self._ids[key] = mid
        return mid

    @staticmethod
    def _texture_source(mesh: "MeshData", m: ImportedMaterial, ref: TextureRef, limits=None):
        """A path, encoded bytes, or (for a height map) the decoded normal map as a tensor."""
        where = f"material {m.name!r}: texture {ref.label}"
        if ref.path is not None and not ref.path.is_file():
            raise SceneError(f"material {m.name!r}: texture file not found: {ref.path}", mesh.path)
        source = ref.path if ref.path is not None else ref.data
        if ref.height_scale is None:
            return source
        from torchpt.textures import height_to_normal, load_texture
        try:
            image, _ = load_texture(source, srgb=False, limits=limits)
        except TorchptError as e:
            raise SceneError(f"{where}: {e}", mesh.path) from None
        height = image.mean(-1) if ref.channel is None else image[..., ref.channel]
        return height_to_normal(height, ref.height_scale, ref.mode)

    def _warn_once(self, label: str, message: str) -> None:
        if (label, message) not in self._warned:
            self._warned.add((label, message))
            warnings.warn(message, stacklevel=3)
