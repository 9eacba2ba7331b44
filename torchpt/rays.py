"""Work items of the wavefront loop: rays, hits and surfaces as frozen dataclasses of tensors.

Every ray carries the index of the path it belongs to (``path``), its pixel and its
sample number; results go back to the film by these indices, never by row order,
which sorting and compaction change.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch


def rows(t: torch.Tensor, index) -> torch.Tensor:
    """``t[index]`` for a row index: ``index_select`` for int64 indices (several times
    faster than advanced indexing on the CPU, and differentiable), views for slices."""
    if isinstance(index, torch.Tensor):
        if index.dtype == torch.bool:
            index = index.nonzero().squeeze(1)
        return t.index_select(0, index)
    return t[index]


def _take(obj, index):
    """Rows ``index`` (int64 indices, a bool mask or a slice) of every tensor field."""
    if isinstance(index, torch.Tensor) and index.dtype == torch.bool:
        index = index.nonzero().squeeze(1)
    return dataclasses.replace(obj, **{f.name: (rows(v, index) if isinstance(v := getattr(obj, f.name), torch.Tensor)
                                                else v) for f in dataclasses.fields(obj)})


@dataclass(frozen=True)
class RayBatch:
    """N rays of live paths.

    origin (N, 3), direction (N, 3) unit length, throughput (N, 3) path weight so far,
    path (N,) int64 row of the batch's path table, pixel (N,) int64 flat pixel index
    (row-major, row 0 = image top), sample (N,) int64 global sample number (with
    ``pixel`` the key of the ray's random stream). pdf (N,): solid-angle density with
    which the BSDF sampled this direction; delta (N,) bool: it came from a Dirac lobe
    or the camera (an emitter it hits then needs no MIS weight). key (N,) int32: the
    ray's random-stream key (a hash of seed, sample and pixel), carried along so that
    sorting and compaction never re-hash it.
    """

    origin: torch.Tensor
    direction: torch.Tensor
    throughput: torch.Tensor
    path: torch.Tensor
    pixel: torch.Tensor
    sample: torch.Tensor
    pdf: torch.Tensor
    delta: torch.Tensor
    key: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.origin.shape[0])

    def select(self, index: torch.Tensor) -> "RayBatch":
        """The rays at ``index`` (int64 indices or a bool mask), keeping their path/pixel keys."""
        return _take(self, index)


@dataclass(frozen=True)
class HitBatch:
    """Closest hits of N rays.

    t (N,): distance along the ray, ``inf`` on a miss. prim (N,) int64: global
    primitive id (triangles first, then spheres), ``-1`` on a miss. bary (N, 2):
    barycentrics (b1, b2) of the hit on a triangle, 0 elsewhere.
    """

    t: torch.Tensor
    prim: torch.Tensor
    bary: torch.Tensor

    @property
    def hit(self) -> torch.Tensor:
        return self.prim >= 0

    def select(self, index: torch.Tensor) -> "HitBatch":
        return _take(self, index)

    @classmethod
    def empty(cls, n: int, device=None, dtype: torch.dtype = torch.float32) -> "HitBatch":
        """``n`` misses: t = inf, prim = -1, barycentrics 0 (what a query starts from)."""
        return cls(t=torch.full((n,), float("inf"), device=device, dtype=dtype),
                   prim=torch.full((n,), -1, device=device, dtype=torch.int64),
                   bary=torch.zeros(n, 2, device=device, dtype=dtype))


@dataclass(frozen=True)
class SurfaceBatch:
    """Local geometry at N hit points.

    position (N, 3); geo_normal (N, 3) unit, outward (it does not depend on the ray);
    shading_normal (N, 3) unit, outward (interpolated vertex normals where present);
    front_face (N,) bool: the ray arrived from the outside; material (N,) int64;
    uv (N, 2) surface parameterisation; tangent (N, 4) or None: dP/du (xyz, not yet
    orthogonal to the shading normal) and the bitangent sign, computed only for
    scenes with normal maps.
    """

    position: torch.Tensor
    geo_normal: torch.Tensor
    shading_normal: torch.Tensor
    front_face: torch.Tensor
    material: torch.Tensor
    uv: torch.Tensor
    tangent: torch.Tensor | None = None

    def select(self, index: torch.Tensor) -> "SurfaceBatch":
        return _take(self, index)


# Wächter & Binder, "A Fast and Robust Method for Avoiding Self-Intersection"
# (Ray Tracing Gems, ch. 6): move the origin a fixed number of float32 ulps off the
# surface, so the offset scales with the hit point's magnitude, plus a small absolute
# offset near the origin where ulps vanish. One change: the absolute part scales with
# the scene's extent (their 1/65536 assumes unit-sized scenes and jumps through the
# 1e-5-thick walls of a Cornell box scaled by 1e-3). 256 ulps can exceed a thin wall
# far from the origin; the renderer therefore traces far-away scenes recentred
# (``Scene.recentered``), where the same walls are thousands of ulps thick.
_ORIGIN = 1.0 / 32.0
_FLOAT_SCALE = 1.0 / 65536.0
_INT_SCALE = 256.0


def offset_constants(extent: float = 1.0) -> tuple[float, float, float]:
    """(absolute step, radius of the absolute region, integer ulps per unit normal) of
    :func:`offset_origin` in float32 for a scene of size ``extent``."""
    return _FLOAT_SCALE * extent, _ORIGIN * extent, _INT_SCALE


def offset_origin(p: torch.Tensor, n: torch.Tensor, extent: float = 1.0) -> torch.Tensor:
    """Spawn point for a ray leaving ``p`` (N, 3) to the side of ``n`` (N, 3).

    ``n`` is the geometric normal flipped to the side the new ray travels; ``extent``
    the scene's size (the largest side of its bounding box). float32 uses integer ulp
    offsets; other dtypes a relative offset of the same size.
    """
    absolute = _FLOAT_SCALE * extent
    if p.dtype == torch.float32:
        of_i = (_INT_SCALE * n).to(torch.int32)
        p_bits = p.view(torch.int32)
        p_i = torch.where(p < 0, p_bits - of_i, p_bits + of_i).view(torch.float32)
        return torch.where(p.abs() < _ORIGIN * extent, p + absolute * n, p_i)
    eps = torch.finfo(p.dtype).eps * _INT_SCALE
    return p + n * (p.abs() * eps + absolute * torch.finfo(p.dtype).eps / torch.finfo(torch.float32).eps)
