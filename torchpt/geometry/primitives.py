"""Packed primitives: world-space triangles, analytic spheres, and instanced meshes.

Every class is a dataclass of tensors in structure-of-arrays form; a
:class:`~torchpt.scene_builder.SceneBuilder` fills them and a :class:`~torchpt.scene.Scene`
holds them. Global primitive ids: triangles first, then spheres, then instance triangles.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from torchpt.geometry.transforms import affine_inverse, face_normals, transform_points


@dataclass
class Triangles:
    """World-space triangle soup. T triangles.

    ``vertices`` (T, 3, 3): corner positions. ``normals`` (T, 3, 3): per-corner
    shading normals, or ``None`` when no mesh has vertex normals (the geometric
    normal is used). ``uvs`` (T, 3, 2) or ``None``. ``material`` (T,) int64,
    ``object`` (T,) int64: index into ``Scene.objects``.
    """

    vertices: torch.Tensor
    normals: torch.Tensor | None
    uvs: torch.Tensor | None
    material: torch.Tensor
    object: torch.Tensor
    tangents: torch.Tensor | None = None  # (T, 3, 4) per-corner (tangent xyz, bitangent sign), from UVs

    def __len__(self) -> int:
        return int(self.vertices.shape[0])


@dataclass
class TriangleObjects:
    """Per-object triangle ranges and bounds for culling. K objects.

    Object k owns triangles ``start[k] : start[k] + count[k]``. ``bbox_min`` and
    ``bbox_max`` are (K, 3) world-space AABBs.
    """

    start: torch.Tensor
    count: torch.Tensor
    bbox_min: torch.Tensor
    bbox_max: torch.Tensor
    names: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.start.shape[0])


@dataclass
class Spheres:
    """S spheres: the unit-diameter sphere (radius 0.5 at the origin) under an affine map.

    ``to_world`` and ``to_object`` are (S, 3, 4) affine matrices ``[A | b]``.
    ``material`` (S,) int64.
    """

    to_world: torch.Tensor
    to_object: torch.Tensor
    material: torch.Tensor

    def __len__(self) -> int:
        return int(self.material.shape[0])


@dataclass
class Instances:
    """Meshes stored once in object space (the bottom level) and the instances placing them.

    Bottom level, B meshes of Tb triangles in all: ``vertices`` (Tb, 3, 3), ``normals``
    (Tb, 3, 3) or ``None``, ``uvs`` (Tb, 3, 2) or ``None``, ``tangents`` (Tb, 3, 4) or
    ``None``, ``material`` (Tb,) int64, all in object space; mesh b owns rows
    ``start[b] : start[b] + count[b]``.

    Top level, K instances: ``to_world`` / ``to_object`` (K, 3, 4) affine ``[A | b]``,
    ``mesh`` (K,) the bottom-level mesh, ``material`` (K,) a material id replacing the
    mesh's face materials or -1, ``offset`` (K,) the first global primitive id of the
    instance relative to ``Scene.num_flat_prims`` (instance k's local triangle j is
    primitive ``num_flat_prims + offset[k] + j``), ``bbox_min`` / ``bbox_max`` (K, 3)
    its exact world AABB.
    """

    vertices: torch.Tensor
    normals: torch.Tensor | None
    uvs: torch.Tensor | None
    tangents: torch.Tensor | None
    face_material: torch.Tensor
    start: torch.Tensor
    count: torch.Tensor
    to_world: torch.Tensor
    to_object: torch.Tensor
    mesh: torch.Tensor
    material: torch.Tensor
    offset: torch.Tensor
    bbox_min: torch.Tensor
    bbox_max: torch.Tensor
    names: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.mesh.shape[0])

    @property
    def num_meshes(self) -> int:
        return int(self.start.shape[0])

    @property
    def num_prims(self) -> int:
        """Triangles the instances place in the world (each instance counts its mesh)."""
        return int(self.count[self.mesh].sum())

    def moved(self, to_world: torch.Tensor) -> "Instances":
        """These instances under new (K, 3, 4) maps: inverses and world boxes recomputed in float64."""
        dt = self.to_world.dtype
        tw = to_world.double()
        lo, hi = instance_bounds(self.vertices, self.start, self.count, self.mesh, tw)
        return dataclasses.replace(self, to_world=tw.to(dt), to_object=affine_inverse(tw).to(dt),
                                   bbox_min=lo.to(dt), bbox_max=hi.to(dt))


def instance_bounds(vertices: torch.Tensor, start: torch.Tensor, count: torch.Tensor, mesh: torch.Tensor,
                    to_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact world AABBs (K, 3) of instances: their mesh's corners mapped by ``to_world`` (K, 3, 4),
    in float64 (one instance at a time, so memory stays at one mesh)."""
    lo, hi = [], []
    for k, b in enumerate(mesh.tolist()):
        s, c = int(start[b]), int(count[b])
        p = transform_points(to_world[k].double(), vertices[s:s + c].reshape(-1, 3).double())
        lo.append(p.amin(0))
        hi.append(p.amax(0))
    return torch.stack(lo), torch.stack(hi)



# The unit cube [-0.5, 0.5]^3: 12 triangles, counter-clockwise seen from outside.
_CUBE_CORNERS = torch.tensor([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)],
                             dtype=torch.float64)
# Faces as quads of corner indices (index = 4*ix + 2*iy + iz), outward-ordered.
_CUBE_QUADS = [(0, 1, 3, 2), (4, 6, 7, 5),  # -x, +x
               (0, 4, 5, 1), (2, 3, 7, 6),  # -y, +y
               (0, 2, 6, 4), (1, 5, 7, 3)]  # -z, +z
_CUBE_FACES = torch.tensor([t for a, b, c, d in _CUBE_QUADS for t in ((a, b, c), (a, c, d))], dtype=torch.int64)
_QUAD_UV = torch.tensor([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=torch.float64)
# Per-corner UVs (12, 3, 2): each face maps the whole [0, 1]^2 square.
UNIT_CUBE_UVS = torch.stack([torch.stack([_QUAD_UV[i] for i in t]) for _ in range(6) for t in ((0, 1, 2), (0, 2, 3))])


def valid_triangles(corners: torch.Tensor) -> torch.Tensor:
    """(F,) bool: the triangles with corners (F, 3, 3) that are finite and have a non-zero area
    (relative to their magnitude, so the test is the same at every scene scale)."""
    area2 = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]).norm(dim=-1)
    scale = corners.abs().amax(dim=(1, 2)).clamp_min(1e-30)
    return torch.isfinite(corners).all(dim=(1, 2)) & (area2 > 1e-14 * scale * scale)


def corner_normals(corners: torch.Tensor) -> torch.Tensor:
    """Per-corner (T, 3, 3) copies of the unit face normals of triangles ``corners`` (T, 3, 3)."""
    return face_normals(corners)[:, None, :].expand(-1, 3, -1)



def unit_cube() -> tuple[torch.Tensor, torch.Tensor]:
    """Vertices (8, 3) and faces (12, 3) of the cube from -0.5 to 0.5."""
    return _CUBE_CORNERS.clone(), _CUBE_FACES.clone()

