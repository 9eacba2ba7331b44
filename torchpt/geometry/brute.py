"""The reference intersector: every ray against every sphere, and against the triangles
of each object whose AABB it enters (per-object culling as candidate (ray, triangle)
pairs, no Python loop over objects).
"""

from __future__ import annotations

import torch

from torchpt.compiling import compiled_or_eager
from torchpt.geometry import kernels
from torchpt.geometry.spheres import SphereSet
from torchpt.rays import HitBatch
from torchpt.scene import Scene

# Triangle sets up to this size may be tested densely (every ray against every triangle).
DENSE_MAX_TRIANGLES = 64


def _dense_closest(o, d, a, b, c, degenerate, watertight: bool):
    """Every ray (n, 3) against every triangle: (t (n,), prim (n,) or -1, bary (n, 2)).

    Triangles (T, 3) each: the corners a, b, c (``watertight``) or v0 and the edges e1, e2.
    No host syncs and no data-dependent shapes, so ``torch.compile`` makes it one or two
    kernels. Exact ties go to the lowest triangle id.
    """
    test = kernels.ray_triangle_watertight if watertight else kernels.ray_triangle
    t, b1, b2 = test(o[:, None], d[:, None], a[None], b[None], c[None])  # (n, T)
    t = torch.where(degenerate[None], float("inf"), t)
    best_t, j = t.min(1)
    hit = torch.isfinite(best_t)
    jj = j[:, None]
    bary = torch.stack([b1.gather(1, jj)[:, 0], b2.gather(1, jj)[:, 0]], -1)
    return best_t, torch.where(hit, j, -1), torch.where(hit[:, None], bary, 0.0)


class BruteForce:
    """Reference intersector. ``pair_budget`` bounds the (ray, primitive) pairs in flight.

    ``watertight`` uses :func:`kernels.ray_triangle_watertight` instead of Möller–Trumbore.
    ``compiled`` (``compile: true``): scenes of at most :data:`DENSE_MAX_TRIANGLES`
    triangles test every ray against every triangle in one compiled graph instead of the
    per-object culling (whose candidate lists need host syncs).
    """

    def __init__(self, vertices: torch.Tensor | None, objects=None, spheres: SphereSet | None = None,
                 pair_budget: int = 1 << 23, watertight: bool = False, compiled: bool = False,
                 dynamic: bool | None = True, dense: bool | None = None) -> None:
        """``vertices`` (T, 3, 3) world-space triangles (None or T = 0: none), ``objects``
        their per-object ranges and boxes (``TriangleObjects``: ``start``, ``count``,
        ``bbox_min``, ``bbox_max``), ``spheres`` a :class:`SphereSet` or None. ``dense``:
        test every ray against every triangle (None: when ``compiled`` and the scene is
        small; eager dense tests hold an (n, T) matrix, for tests of the sync-free query)."""
        self.pair_budget = int(pair_budget)
        self.num_triangles = 0 if vertices is None else len(vertices)
        self.has_triangles = self.num_triangles > 0
        if self.has_triangles:
            v = vertices
            self.v = v
            self.degenerate = kernels.degenerate_triangles(v)
            self.v0, self.e1, self.e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
            self.obj_start, self.obj_count = objects.start.to(v.device), objects.count.to(v.device)
            self.obj_min, self.obj_max = objects.bbox_min, objects.bbox_max
        self.spheres = spheres
        self.has_spheres = self.spheres is not None
        self.watertight = bool(watertight)
        self.dense = (bool(compiled) and 0 < self.num_triangles <= DENSE_MAX_TRIANGLES if dense is None
                      else bool(dense) and self.num_triangles > 0)
        if self.dense:
            self._dense_closest = (compiled_or_eager(_dense_closest, "the dense triangle test", dynamic) if compiled
                                   else _dense_closest)
        # Dense tests (or none) wait on nothing: a CUDA graph can hold the query; the
        # culling's candidate lists have data-dependent sizes.
        self.capturable = self.dense or not self.has_triangles

    @classmethod
    def from_scene(cls, scene: Scene, pair_budget: int = 1 << 23, **kw) -> "BruteForce":
        """The reference over ``scene``'s world-space triangles, their objects and its spheres."""
        tri = scene.triangles
        return cls(None if tri is None else tri.vertices, scene.objects,
                   SphereSet.from_scene(scene, int(pair_budget)), pair_budget, **kw)

    # ------------------------------------------------------------------------------------------
    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch:
        n = origin.shape[0]
        best = HitBatch.empty(n, origin.device, origin.dtype)
        if n == 0:
            return best
        if self.dense:
            # The watertight test wants the corners themselves (see _tri_test).
            tri = self.v.unbind(1) if self.watertight else (self.v0, self.e1, self.e2)
            best = HitBatch(*self._dense_closest(origin, direction, *tri, self.degenerate, self.watertight))
        elif self.has_triangles:
            best = self._triangles_closest(origin, direction)
        if self.has_spheres:
            best = self.spheres.merge_closest(best, origin, direction, self.num_triangles)
        return best

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """True where something lies strictly between the origin and ``t_max`` (N,)."""
        if self.dense or origin.shape[0] == 0:
            return self.closest_hit(origin, direction).t < t_max
        hit = torch.zeros(origin.shape[0], dtype=torch.bool, device=origin.device)
        if self.has_triangles:  # the nearest t only: no barycentrics, no ids
            hit = self._triangles_closest(origin, direction, t_only=True) < t_max
        if self.has_spheres:
            hit = hit | self.spheres.occluded(origin, direction, t_max)
        return hit

    # ------------------------------------------------------------------------------------------
    def _tri(self, o: torch.Tensor, d: torch.Tensor, tri: torch.Tensor):
        t, b1, b2 = self._tri_test(o, d, tri)
        deg = self.degenerate[tri]
        return torch.where(deg, float("inf"), t), torch.where(deg, 0.0, b1), torch.where(deg, 0.0, b2)

    def _tri_test(self, o: torch.Tensor, d: torch.Tensor, tri: torch.Tensor):
        if self.watertight:
            # The corners themselves: v0 + e1 is not v1 in floating point, and the watertight
            # guarantee needs shared corners bit-identical in both triangles.
            v = self.v[tri]
            return kernels.ray_triangle_watertight(o, d, v[..., 0, :], v[..., 1, :], v[..., 2, :])
        return kernels.ray_triangle(o, d, self.v0[tri], self.e1[tri], self.e2[tri])

    def _triangles_closest(self, o: torch.Tensor, d: torch.Tensor, t_only: bool = False) -> HitBatch | torch.Tensor:
        """Closest triangle hits of rays o, d (n, 3); with ``t_only`` just their t (n,)."""
        n = o.shape[0]
        inv_d = 1.0 / d
        step = max(1, self.pair_budget // max(self.num_triangles, 1))
        best_t = torch.full((n,), float("inf"), device=o.device, dtype=o.dtype)
        best_tri = torch.full((n,), -1, device=o.device, dtype=torch.int64)
        for i in range(0, n, step):
            sl = slice(i, min(n, i + step))
            _, _, box_hit = kernels.ray_aabb(o[sl, None], inv_d[sl, None], self.obj_min, self.obj_max)  # (n, K)
            ray_idx, obj_idx = box_hit.nonzero(as_tuple=True)
            counts = self.obj_count[obj_idx]
            total = int(counts.sum()) if counts.numel() else 0
            if total == 0:
                continue
            # Expand each (ray, object) pair to the object's contiguous triangle range.
            pair = torch.repeat_interleave(torch.arange(counts.shape[0], device=o.device), counts,
                                           output_size=total)
            first = torch.cumsum(counts, 0) - counts
            tri = self.obj_start[obj_idx][pair] + (torch.arange(total, device=o.device) - first[pair])
            ray = ray_idx[pair] + i
            t, _, _ = self._tri(o[ray], d[ray], tri)
            best_t = best_t.scatter_reduce(0, ray, t, reduce="amin")
            if t_only:
                continue
            winner = (t == best_t[ray]) & torch.isfinite(t)
            best_tri = best_tri.scatter_reduce(0, ray[winner], tri[winner], reduce="amax")
        if t_only:
            return best_t
        hit = best_tri >= 0
        tri = best_tri.clamp_min(0)
        _, b1, b2 = self._tri(o, d, tri)
        zero = torch.zeros_like(b1)
        return HitBatch(t=best_t, prim=best_tri,
                        bary=torch.stack([torch.where(hit, b1, zero), torch.where(hit, b2, zero)], -1))

