"""Two-level ray queries: the world-space part of a scene plus instances of object-space meshes.

Each bottom-level mesh of :class:`~torchpt.scene.Instances` gets its own accelerator,
built once by the same rules as the flat part (:func:`~torchpt.geometry.intersect.make_intersector`:
brute force, torch BVH, Embree or Triton), however many instances place it. A query
first answers the flat part (world triangles and spheres), then, per instance (a Python
loop over instances, never over rays): the rays entering the instance's world AABB no
farther than their best hit so far are mapped into object space by the instance's
``to_object`` *without* renormalising the direction, so the object-space ``t`` is the
world-space ``t``; the bottom-level answer replaces a ray's hit only where it is
strictly nearer (any-hit: OR). The result is that of the flattened scene, up to
rounding of the mapped rays.

Each instance costs one ``nonzero`` over the rays (a device sync on CUDA) per query.
"""

from __future__ import annotations

import torch

from torchpt.geometry import kernels
from torchpt.rays import HitBatch


def _mesh_scene(scene, vertices: torch.Tensor):
    """A scene holding only ``vertices`` (T, 3, 3), one object: what the flat accelerators take."""
    from torchpt.scene import Scene, TriangleObjects, Triangles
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
    """:class:`~torchpt.geometry.intersect.Intersector` over ``flat`` (the world-space triangles
    and spheres, ids ``[0, T + S)``) and the scene's instances (ids from ``T + S``).

    ``accel`` and ``watertight`` choose each bottom-level accelerator as
    :func:`~torchpt.geometry.intersect.make_intersector` does for a scene of that mesh alone.
    """

    def __init__(self, scene, flat, accel: str = "auto", watertight: bool = False) -> None:
        from torchpt.geometry.intersect import flat_intersector
        self.flat = flat
        self.num_triangles = flat.num_triangles
        self.base = scene.num_flat_prims
        inst = scene.instances
        self.meshes = [flat_intersector(_mesh_scene(scene, inst.vertices[s:s + c]), accel, watertight)
                       for s, c in zip(inst.start.tolist(), inst.count.tolist())]
        self.mesh = inst.mesh.tolist()
        self.offset = inst.offset.tolist()
        self.A, self.b = inst.to_object[:, :, :3], inst.to_object[:, :, 3]
        self.box_min, self.box_max = inst.bbox_min, inst.bbox_max

    def _candidates(self, o, inv_d, k: int, t_limit: torch.Tensor) -> torch.Tensor:
        """Rows of the rays that enter instance k's world box before ``t_limit``."""
        t_near, _, hit = kernels.ray_aabb(o, inv_d, self.box_min[k], self.box_max[k])
        return (hit & (t_near < t_limit)).nonzero().squeeze(1)

    def _to_object(self, k: int, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        A = self.A[k]
        return o @ A.T + self.b[k], d @ A.T  # d not renormalised: t stays the world t

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch:
        best = self.flat.closest_hit(origin, direction)
        if origin.shape[0] == 0:
            return best
        inv_d = 1.0 / direction
        t, prim, bary = best.t, best.prim, best.bary
        for k, m in enumerate(self.mesh):
            idx = self._candidates(origin, inv_d, k, t)
            if idx.numel() == 0:
                continue
            h = self.meshes[m].closest_hit(*self._to_object(k, origin[idx], direction[idx]))
            closer = h.t < t[idx]
            sel = idx[closer]
            t = t.index_put((sel,), h.t[closer])
            prim = prim.index_put((sel,), h.prim[closer] + (self.base + self.offset[k]))
            bary = bary.index_put((sel,), h.bary[closer])
        return HitBatch(t=t, prim=prim, bary=bary)

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """True where something lies strictly between the origin and ``t_max`` (N,)."""
        hit = self.flat.any_hit(origin, direction, t_max)
        if origin.shape[0] == 0:
            return hit
        inv_d = 1.0 / direction
        for k, m in enumerate(self.mesh):
            # Rays already blocked need no further test: their limit becomes 0.
            idx = self._candidates(origin, inv_d, k, torch.where(hit, torch.zeros_like(t_max), t_max))
            if idx.numel() == 0:
                continue
            h = self.meshes[m].any_hit(*self._to_object(k, origin[idx], direction[idx]), t_max[idx])
            hit = hit.index_put((idx,), h | hit[idx])
        return hit
