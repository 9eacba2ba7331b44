"""Ray-scene queries behind one interface, so a BVH can slot in.

:class:`Intersector` is the contract: ``closest_hit(origin, direction)`` and
``any_hit(origin, direction, t_max)``. :class:`BruteForce` is the reference: every
ray against every sphere, and every ray against the triangles of each object whose
AABB it enters (per-object culling as candidate (ray, triangle) pairs, no Python
loop over objects).
"""

from __future__ import annotations

from typing import Protocol

import torch

from torchpt.geometry import kernels
from torchpt.rays import HitBatch
from torchpt.scene import Scene


class Intersector(Protocol):
    num_triangles: int

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch: ...

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor: ...


def _empty_hits(n: int, device, dtype) -> HitBatch:
    return HitBatch(t=torch.full((n,), float("inf"), device=device, dtype=dtype),
                    prim=torch.full((n,), -1, device=device, dtype=torch.int64),
                    bary=torch.zeros(n, 2, device=device, dtype=dtype))


class BruteForce:
    """Reference intersector. ``pair_budget`` bounds the (ray, primitive) pairs in flight."""

    def __init__(self, scene: Scene, pair_budget: int = 1 << 23) -> None:
        self.pair_budget = int(pair_budget)
        tri = scene.triangles
        self.num_triangles = 0 if tri is None else len(tri)
        self.has_triangles = self.num_triangles > 0
        if self.has_triangles:
            v = tri.vertices
            self.v0, self.e1, self.e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
            obj = scene.objects
            self.obj_start, self.obj_count = obj.start.to(v.device), obj.count.to(v.device)
            self.obj_min, self.obj_max = obj.bbox_min, obj.bbox_max
        sph = scene.spheres
        self.has_spheres = sph is not None and len(sph) > 0
        if self.has_spheres:
            self.sph_A, self.sph_b = sph.to_object[:, :, :3], sph.to_object[:, :, 3]

    # ------------------------------------------------------------------------------------------
    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch:
        n = origin.shape[0]
        best = _empty_hits(n, origin.device, origin.dtype)
        if n == 0:
            return best
        if self.has_triangles:
            best = self._triangles_closest(origin, direction)
        if self.has_spheres:
            t_s, idx_s = self._spheres_closest(origin, direction)
            closer = t_s < best.t
            best = HitBatch(t=torch.where(closer, t_s, best.t),
                            prim=torch.where(closer, idx_s + self.num_triangles, best.prim),
                            bary=torch.where(closer[:, None], torch.zeros_like(best.bary), best.bary))
        return best

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """True where something lies strictly between the origin and ``t_max`` (N,)."""
        return self.closest_hit(origin, direction).t < t_max

    # ------------------------------------------------------------------------------------------
    def _spheres_closest(self, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        S = self.sph_A.shape[0]
        step = max(1, self.pair_budget // S)
        ts, ids = [], []
        for i in range(0, o.shape[0], step):
            oc, dc = o[i:i + step], d[i:i + step]
            o_obj = torch.einsum("sij,nj->nsi", self.sph_A, oc) + self.sph_b
            d_obj = torch.einsum("sij,nj->nsi", self.sph_A, dc)
            t = kernels.ray_unit_sphere(o_obj, d_obj)  # (n, S)
            tmin, arg = t.min(dim=1)
            ts.append(tmin)
            ids.append(torch.where(torch.isfinite(tmin), arg, torch.full_like(arg, -1)))
        return torch.cat(ts), torch.cat(ids)

    def _triangles_closest(self, o: torch.Tensor, d: torch.Tensor) -> HitBatch:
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
            t, _, _ = kernels.ray_triangle(o[ray], d[ray], self.v0[tri], self.e1[tri], self.e2[tri])
            best_t = best_t.scatter_reduce(0, ray, t, reduce="amin")
            winner = (t == best_t[ray]) & torch.isfinite(t)
            best_tri = best_tri.scatter_reduce(0, ray[winner], tri[winner], reduce="amax")
        hit = best_tri >= 0
        tri = best_tri.clamp_min(0)
        _, b1, b2 = kernels.ray_triangle(o, d, self.v0[tri], self.e1[tri], self.e2[tri])
        zero = torch.zeros_like(b1)
        return HitBatch(t=best_t, prim=best_tri,
                        bary=torch.stack([torch.where(hit, b1, zero), torch.where(hit, b2, zero)], -1))


def make_intersector(scene: Scene, accel: str = "auto") -> Intersector:
    """The accelerator named by ``accel`` (``brute`` | ``auto``)."""
    if accel in ("auto", "brute", "bruteforce"):
        return BruteForce(scene)
    from torchpt.errors import ConfigError
    raise ConfigError(f"unknown accelerator {accel!r}; known: auto, brute")
