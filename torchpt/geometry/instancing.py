"""Two-level ray queries: the world-space part of a scene plus instances of object-space meshes.

Each bottom-level mesh of :class:`~torchpt.geometry.primitives.Instances` gets its own accelerator,
built once by the same rules as the flat part (:func:`~torchpt.geometry.intersect.make_intersector`:
brute force, torch BVH, Embree or Triton), however many instances place it. A query
first answers the flat part (world triangles and spheres), then
every (ray, instance) pair whose world AABB the ray enters before its best hit so far
(one batched slab test over all instances), grouped by bottom-level mesh: each pair's
ray is mapped into object space by its instance's ``to_object`` *without* renormalising
the direction, so the object-space ``t`` is the world-space ``t``, and all pairs of a
mesh go to its accelerator in one query. Per ray the nearest pair hit replaces its hit
where strictly nearer (any-hit: OR). The result is that of the flattened scene, up to
rounding of the mapped rays.

The Python loops are over ray chunks (``pair_budget``) and bottom-level meshes, never
over rays or instances; each costs a ``nonzero`` (a device sync on CUDA) per query.
"""

from __future__ import annotations

import torch

from torchpt.geometry import kernels
from torchpt.geometry.primitives import Instances, TriangleObjects, Triangles
from torchpt.geometry.queries import Intersector
from torchpt.rays import HitBatch
from torchpt.scene import Scene


def bottom_level_scene(scene: Scene, vertices: torch.Tensor) -> Scene:
    """A scene holding only ``vertices`` (T, 3, 3), one object: what the flat accelerators
    take for one bottom-level mesh (object space) of ``scene``."""
    n = vertices.shape[0]
    zeros = torch.zeros(n, dtype=torch.int64, device=vertices.device)
    flat = vertices.reshape(-1, 3)
    tri = Triangles(vertices=vertices, normals=None, uvs=None, material=zeros, object=zeros)
    obj = TriangleObjects(start=torch.zeros(1, dtype=torch.int64, device=vertices.device),
                          count=torch.tensor([n], device=vertices.device),
                          bbox_min=flat.amin(0, keepdim=True), bbox_max=flat.amax(0, keepdim=True))
    return Scene(name=scene.name, camera=scene.camera, materials=scene.materials, triangles=tri, objects=obj,
                 spheres=None)


class InstancedIntersector:
    """:class:`~torchpt.geometry.queries.Intersector` over ``flat`` (the world-space triangles
    and spheres, ids ``[0, base)``) and the ``instances`` (ids from ``base``, the scene's
    ``num_flat_prims``).

    ``meshes`` holds one intersector per bottom-level mesh, over that mesh alone in object
    space (:func:`bottom_level_scene`; :func:`~torchpt.geometry.intersect.make_intersector`
    builds them by the flat part's rules). ``pair_budget`` bounds the (ray, instance) box
    tests in flight.
    """

    def __init__(self, flat: Intersector, meshes: list[Intersector], instances: Instances, base: int,
                 pair_budget: int = 1 << 22) -> None:
        self.flat = flat
        self.num_triangles = flat.num_triangles
        self.base = int(base)
        inst = instances
        self.meshes = list(meshes)
        self.mesh, self.offset = inst.mesh, inst.offset
        self.A, self.b = inst.to_object[:, :, :3], inst.to_object[:, :, 3]
        self.box_min, self.box_max = inst.bbox_min, inst.bbox_max
        self.pair_budget = int(pair_budget)

    def _pairs(self, o: torch.Tensor, d: torch.Tensor, t_limit: torch.Tensor):
        """Per bottom-level mesh: (ray rows, instances) of the rays entering an instance's world
        box before ``t_limit``, in (ray, instance) order, and those rays in object space."""
        K = self.A.shape[0]
        inv_d = 1.0 / d
        step = max(1, self.pair_budget // K)
        ray, inst = [], []
        for i in range(0, o.shape[0], step):
            t_near, _, hit = kernels.ray_aabb(o[i:i + step, None], inv_d[i:i + step, None], self.box_min, self.box_max)
            r, k = (hit & (t_near < t_limit[i:i + step, None])).nonzero(as_tuple=True)
            ray.append(r + i)
            inst.append(k)
        ray, inst = torch.cat(ray), torch.cat(inst)
        for m, accel in enumerate(self.meshes):
            if len(self.meshes) > 1:
                sel = (self.mesh[inst] == m).nonzero().squeeze(1)
                r, k = ray[sel], inst[sel]
            else:
                r, k = ray, inst
            if r.numel() == 0:
                continue
            A = self.A[k]
            # d is not renormalised: the object-space t is the world t.
            o_obj = torch.einsum("pij,pj->pi", A, o[r]) + self.b[k]
            yield accel, r, k, o_obj, torch.einsum("pij,pj->pi", A, d[r])

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch:
        best = self.flat.closest_hit(origin, direction)
        if origin.shape[0] == 0:
            return best
        t, prim, bary = best.t, best.prim, best.bary
        for accel, r, k, o_obj, d_obj in self._pairs(origin, direction, t):
            h = accel.closest_hit(o_obj, d_obj)
            # Per ray the nearest of its pairs, where strictly nearer than its best so far;
            # among equal t the first pair (the lowest instance) wins.
            t_new = t.scatter_reduce(0, r, h.t, reduce="amin")
            win = (h.t == t_new[r]) & (h.t < t[r])
            pair = torch.arange(r.shape[0], device=r.device)
            first = torch.full_like(prim, r.shape[0]).scatter_reduce(0, r[win], pair[win], reduce="amin")
            rows = (first < r.shape[0]).nonzero().squeeze(1)
            p = first[rows]
            t = t.index_put((rows,), h.t[p])
            prim = prim.index_put((rows,), h.prim[p] + self.offset[k[p]] + self.base)
            bary = bary.index_put((rows,), h.bary[p])
        return HitBatch(t=t, prim=prim, bary=bary)

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """True where something lies strictly between the origin and ``t_max`` (N,)."""
        hit = self.flat.any_hit(origin, direction, t_max)
        if origin.shape[0] == 0:
            return hit
        # Rays already blocked need no further test: their limit becomes 0.
        limit = torch.where(hit, 0.0, t_max)
        for accel, r, _, o_obj, d_obj in self._pairs(origin, direction, limit):
            h = accel.any_hit(o_obj, d_obj, t_max[r])
            hit = hit.index_put((r[h],), torch.ones_like(r[h], dtype=torch.bool))
        return hit
