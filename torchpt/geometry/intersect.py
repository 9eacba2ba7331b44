"""Ray-scene queries behind one interface, so a BVH can slot in.

:class:`Intersector` is the contract: ``closest_hit(origin, direction)`` and
``any_hit(origin, direction, t_max)``. :class:`BruteForce` is the reference: every
ray against every sphere, and every ray against the triangles of each object whose
AABB it enters (per-object culling as candidate (ray, triangle) pairs, no Python
loop over objects).
"""

from __future__ import annotations

import functools
import os

from typing import Protocol

import torch

from torchpt.compiling import compiled_or_eager, compiles_ray_query
from torchpt.geometry import kernels
from torchpt.geometry.transforms import matvec_spelled
from torchpt.rays import HitBatch
from torchpt.scene import Scene


class Intersector(Protocol):
    num_triangles: int

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch: ...

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor: ...


def add_unoccluded(accel, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor, path: torch.Tensor,
                   contrib: torch.Tensor, radiance: torch.Tensor) -> torch.Tensor:
    """Shadow rays' light: ``radiance`` (P, 3) plus ``contrib`` (N, 3) at rows ``path``
    (N,) for the rays (origin, direction (N, 3), t_max (N,)) that nothing blocks before
    t_max. Through the accelerator's fused kernel where it has one (which may add in
    place, without gradients); else an any-hit query and an out-of-place ``index_add``."""
    fused = getattr(accel, "add_unoccluded", None)
    if fused is not None:
        return fused(origin, direction, t_max, path, contrib, radiance)
    return add_unoccluded_by_mask(accel, origin, direction, t_max, path, contrib, radiance)


def add_unoccluded_by_mask(accel, origin, direction, t_max, path, contrib, radiance) -> torch.Tensor:
    """:func:`add_unoccluded` through ``accel.any_hit``: the reference, differentiable."""
    blocked = accel.any_hit(origin, direction, t_max)
    return radiance.index_add(0, path, torch.where(blocked[:, None], 0.0, contrib))


def _empty_hits(n: int, device, dtype) -> HitBatch:
    return HitBatch(t=torch.full((n,), float("inf"), device=device, dtype=dtype),
                    prim=torch.full((n,), -1, device=device, dtype=torch.int64),
                    bary=torch.zeros(n, 2, device=device, dtype=dtype))


def _to_objects(A, v, spelled: bool):
    """A (S, 3, 3) applied to v (n, 3): (n, S, 3). ``spelled`` writes the products out
    per component, elementwise work that torch.compile fuses with the sphere test (an
    einsum there stays a separate cuBLAS call per query); eagerly the einsum's one matmul
    is faster."""
    if not spelled:
        return torch.einsum("sij,nj->nsi", A, v)
    return matvec_spelled(A[None], v[:, None])


#: Up to this many spheres the compiled test is unrolled, one sphere after another.
#: Over a symbolic sphere count (compile's dynamic shapes) the nearest-of-S step is a
#: reduction kernel that costs about ten times the elementwise work around it (for one
#: sphere on a GPU, a sixth of a Cornell batch's kernel time).
UNROLL_SPHERES = 16


def _sphere_t(A, b, o, d, s: int):
    """t (n,) of rays o, d (n, 3) against sphere s alone, elementwise (see below)."""
    return kernels.ray_unit_sphere(matvec_spelled(A[s], o) + b[s], matvec_spelled(A[s], d), kernels.dot_spelled)


def _spheres_closest(A, b, o, d, spelled: bool = False):
    """Rays o, d (n, 3) against the spheres x = A^-1 (u - b), |u| = 0.5 (A (S, 3, 3), b (S, 3)):
    (t (n,), sphere index (n,) or -1). ``spelled`` (compiled): elementwise only, and
    with at most UNROLL_SPHERES spheres one sphere at a time (ties go to the lower index)."""
    if spelled and A.shape[0] <= UNROLL_SPHERES:
        best = torch.full_like(o[:, 0], float("inf"))
        arg = torch.full_like(o[:, 0], -1, dtype=torch.int64)
        for s in range(A.shape[0]):
            t = _sphere_t(A, b, o, d, s)
            arg = torch.where(t < best, s, arg)
            best = torch.minimum(best, t)
        return best, arg
    o_obj = _to_objects(A, o, spelled) + b
    d_obj = _to_objects(A, d, spelled)
    t = kernels.ray_unit_sphere(o_obj, d_obj, kernels.dot_spelled if spelled else kernels._dot)  # (n, S)
    tmin, arg = t.min(dim=1)
    return tmin, torch.where(torch.isfinite(tmin), arg, torch.full_like(arg, -1))


def _spheres_occluded(A, b, o, d, t_max, spelled: bool = False):
    """(n,) bool: some sphere (as in :func:`_spheres_closest`) lies within (0, t_max (n,))
    of the rays. Shadow rays need no index: one comparison per sphere, no nearest."""
    if spelled and A.shape[0] <= UNROLL_SPHERES:
        hit = torch.zeros_like(o[:, 0], dtype=torch.bool)
        for s in range(A.shape[0]):
            hit = hit | (_sphere_t(A, b, o, d, s) < t_max)
        return hit
    return _spheres_closest(A, b, o, d, spelled)[0] < t_max


class SphereSet:
    """The analytic spheres of a scene, tested against every ray (scenes hold few).

    Shared by all intersectors: the accelerators cover triangles only and merge this
    result in, so sphere hits are identical whichever accelerator runs.
    """

    def __init__(self, to_object: torch.Tensor, pair_budget: int = 1 << 23) -> None:
        self.A, self.b = to_object[:, :, :3], to_object[:, :, 3]  # (S, 3, 3), (S, 3)
        self.pair_budget = int(pair_budget)

    @classmethod
    def from_scene(cls, scene: Scene, pair_budget: int = 1 << 23) -> "SphereSet | None":
        sph = scene.spheres
        return cls(sph.to_object, pair_budget) if sph is not None and len(sph) > 0 else None

    _test = staticmethod(_spheres_closest)
    _occluded = staticmethod(_spheres_occluded)

    def compile(self) -> None:
        """``compile: true``: run the tests through torch.compile (one kernel each)."""
        self._test = compiled_or_eager(functools.partial(_spheres_closest, spelled=True), "the sphere test")
        self._occluded = compiled_or_eager(functools.partial(_spheres_occluded, spelled=True),
                                           "the sphere shadow test")

    def _chunks(self, n: int):
        step = max(1, self.pair_budget // self.A.shape[0])
        return [slice(i, i + step) for i in range(0, n, step)] if n > step else None

    def closest(self, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rays (N, 3) -> (t (N,), local sphere index (N,) int64, -1 on a miss)."""
        chunks = self._chunks(o.shape[0])
        if chunks is None:
            return self._test(self.A, self.b, o, d)
        ts, ids = zip(*(self._test(self.A, self.b, o[c], d[c]) for c in chunks))
        return torch.cat(ts), torch.cat(ids)

    def occluded(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """Rays (N, 3), t_max (N,) -> (N,) bool: a sphere lies strictly before t_max."""
        chunks = self._chunks(o.shape[0])
        if chunks is None:
            return self._occluded(self.A, self.b, o, d, t_max)
        return torch.cat([self._occluded(self.A, self.b, o[c], d[c], t_max[c]) for c in chunks])

    def merge_closest(self, best: HitBatch, o: torch.Tensor, d: torch.Tensor, num_triangles: int) -> HitBatch:
        """``best`` with each ray's hit replaced by a strictly nearer sphere hit (ids offset by T)."""
        t_s, idx_s = self.closest(o, d)
        closer = t_s < best.t
        return HitBatch(t=torch.where(closer, t_s, best.t),
                        prim=torch.where(closer, idx_s + num_triangles, best.prim),
                        bary=torch.where(closer[:, None], 0.0, best.bary))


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

    def __init__(self, scene: Scene, pair_budget: int = 1 << 23, watertight: bool = False,
                 compiled: bool = False) -> None:
        self.pair_budget = int(pair_budget)
        tri = scene.triangles
        self.num_triangles = 0 if tri is None else len(tri)
        self.has_triangles = self.num_triangles > 0
        if self.has_triangles:
            v = tri.vertices
            self.v = v
            self.degenerate = kernels.degenerate_triangles(v)
            self.v0, self.e1, self.e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
            obj = scene.objects
            self.obj_start, self.obj_count = obj.start.to(v.device), obj.count.to(v.device)
            self.obj_min, self.obj_max = obj.bbox_min, obj.bbox_max
        self.spheres = SphereSet.from_scene(scene, self.pair_budget)
        self.has_spheres = self.spheres is not None
        self.watertight = bool(watertight)
        self.dense = bool(compiled) and 0 < self.num_triangles <= DENSE_MAX_TRIANGLES
        if self.dense:
            self._dense_closest = compiled_or_eager(_dense_closest, "the dense triangle test")

    # ------------------------------------------------------------------------------------------
    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch:
        n = origin.shape[0]
        best = _empty_hits(n, origin.device, origin.dtype)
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


ACCELERATORS = ("auto", "brute", "torch", "embree", "triton")
# Below this many triangles a BVH buys nothing over testing everything.
BRUTE_FORCE_BELOW = 64


def resolve_accel(accel: str, num_triangles: int, device: torch.device | str,
                  dtype: torch.dtype = torch.float32) -> str:
    """The concrete backend ``accel`` means for a scene of ``num_triangles`` on ``device``.

    ``auto``: brute force under :data:`BRUTE_FORCE_BELOW` triangles; else Triton on CUDA
    when ``triton`` imports; else Embree on CPU when ``embreex`` imports; else the torch BVH.
    Embree and the Triton kernel trace in float32, so float64 scenes use the torch BVH
    (their float32 hits would undo float64's tiny spawn offsets: self-intersections).
    """
    from torchpt.errors import ConfigError
    if accel == "bruteforce":
        accel = "brute"
    if accel not in ACCELERATORS:
        raise ConfigError(f"unknown accelerator {accel!r}; known: {', '.join(ACCELERATORS)}")
    if accel in ("embree", "triton") and dtype != torch.float32:
        raise ConfigError(f"accel {accel!r} traces in float32; use accel 'torch' or 'brute' for {dtype}")
    dev = torch.device(device)
    if accel == "triton":
        from torchpt.geometry import bvh_triton
        # (TRITON_INTERPRET=1 runs the kernels on the CPU, slowly: how the tests check them.)
        if dev.type != "cuda" and os.environ.get("TRITON_INTERPRET") != "1":
            raise ConfigError(f"accel 'triton' runs on CUDA only, and this render is on {dev.type}; "
                              "use accel 'auto', 'torch' or 'embree' there")
        if not bvh_triton.available():
            raise ConfigError("accel 'triton' needs the triton package, which does not import here")
    if accel == "embree":
        from torchpt.geometry import embree
        if not embree.available():
            raise ConfigError("accel 'embree' needs the embreex package (pip install embreex), "
                              "which does not import here")
    if accel != "auto":
        return accel
    if num_triangles < BRUTE_FORCE_BELOW:
        return "brute"
    if dtype != torch.float32:
        return "torch"
    if dev.type == "cuda":
        from torchpt.geometry import bvh_triton
        return "triton" if bvh_triton.available() else "torch"
    if dev.type == "cpu":
        from torchpt.geometry import embree
        if embree.available():
            return "embree"
    return "torch"


def make_intersector(scene: Scene, accel: str = "auto", watertight: bool = False, compiled: bool = False) -> Intersector:
    """The accelerator named by ``accel``: ``auto`` | ``brute`` | ``torch`` | ``embree`` | ``triton``.

    See :func:`resolve_accel` for what ``auto`` picks. ``watertight`` selects the
    Woop–Benthin–Wald triangle test (brute, torch and triton; Embree keeps its own test).
    A scene with instances gets an :class:`~torchpt.geometry.instancing.InstancedIntersector`:
    this choice for its world-space part and for each of its bottom-level meshes.
    """
    flat = flat_intersector(scene, accel, watertight, compiled)
    if scene.instances is None or len(scene.instances) == 0:
        return flat
    from torchpt.geometry.instancing import InstancedIntersector
    return InstancedIntersector(scene, flat, accel, watertight)


def flat_intersector(scene: Scene, accel: str = "auto", watertight: bool = False, compiled: bool = False) -> Intersector:
    """:func:`make_intersector` for the world-space triangles and spheres of ``scene`` alone.

    ``compiled`` compiles each ray query where that pays (:func:`compiles_ray_query`)."""
    acc = _flat_intersector(scene, accel, watertight, compiled)
    spheres = getattr(getattr(acc, "base", acc), "spheres", None)
    if compiled and spheres is not None and compiles_ray_query("spheres", scene.device):
        spheres.compile()
    return acc


def _flat_intersector(scene: Scene, accel: str, watertight: bool, compiled: bool) -> Intersector:
    n_tri = 0 if scene.triangles is None else len(scene.triangles)
    kind = resolve_accel(accel, n_tri, scene.device, scene.materials.base_color.dtype)
    if kind == "brute" or n_tri == 0:
        return BruteForce(scene, watertight=watertight, compiled=compiled and compiles_ray_query("dense", scene.device))
    if kind == "torch":
        from torchpt.geometry.bvh import BVHIntersector
        acc = BVHIntersector(scene, watertight=watertight)
        if acc.tris is not None:
            acc.tris.compile = compiled and compiles_ray_query("slab", scene.device)
        return acc
    if kind == "embree":
        from torchpt.geometry.embree import EmbreeIntersector
        return EmbreeIntersector(scene)
    from torchpt.geometry.bvh_triton import TritonBVHIntersector
    return TritonBVHIntersector(scene, watertight=watertight)
