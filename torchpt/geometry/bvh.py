"""The torch BVH intersector: the reference traversal, on any device.

:class:`TriangleBVH` answers closest- and any-hit queries against triangles through
the binned-SAH tree of :mod:`torchpt.geometry.bvh_build`, collapsed to a wide tree and
walked as a wavefront of (ray, node) pairs (:mod:`torchpt.geometry.bvh_wide`).
:class:`BVHIntersector` puts it together with the scene's spheres behind the
:class:`~torchpt.geometry.queries.Intersector` contract. The fast paths use the same
tree: a Triton kernel on CUDA (:mod:`torchpt.geometry.bvh_triton`), Embree on CPUs.
"""

from __future__ import annotations

import functools

import torch

from torchpt.geometry import kernels
from torchpt.geometry.bvh_build import BVH, build_bvh
from torchpt.geometry.bvh_wide import WideBVH, collapse, compiled_leaf_test, compiled_slab_test, wavefront_query
from torchpt.geometry.spheres import SphereSet
from torchpt.options import TracerOptions
from torchpt.rays import HitBatch


class TriangleBVH:
    """Closest- and any-hit queries against triangles ``vertices`` (T, 3, 3) through a BVH.

    Triangles are stored in leaf order (``tri_rows``), so a leaf is a contiguous slice.
    ``watertight`` selects the Woop–Benthin–Wald test over Möller–Trumbore. ``bvh``: a
    tree built already (else :func:`~torchpt.geometry.bvh_build.build_bvh` with
    ``build_kw``). ``options.bvh_width`` sets the wide tree's width; ``compiled``
    (``compile: true``) runs each traversal step's slab and triangle tests through
    ``torch.compile``. ``probe`` and ``dense`` schedule the traversal's steps
    (:func:`~torchpt.geometry.bvh_wide.wavefront_query`; None: the device's choice); the
    hits are the same either way, so only tests set them.
    """

    def __init__(self, vertices: torch.Tensor, bvh: BVH | None = None, watertight: bool = False,
                 options: TracerOptions = TracerOptions(), compiled: bool = False, probe: bool | None = None,
                 dense: bool | None = None, **build_kw) -> None:
        self.bvh = bvh if bvh is not None else build_bvh(vertices, **build_kw)
        v = vertices[self.bvh.prim_index]
        self.v = v  # (T, 3, 3) in leaf order; the watertight test wants the corners themselves
        self.watertight = watertight
        self.T = int(vertices.shape[0])
        self.width = options.bvh_width_on(vertices.device)
        self.compiled = bool(compiled)
        self.probe, self.dense = probe, dense
        # What the triangle test reads, one row per triangle (leaf order) so a test gathers
        # one row: the corners (watertight) or v0 and the edges e1, e2 (Moller-Trumbore).
        # Degenerate triangles get NaN rows: every comparison of either test is then false,
        # so they are never hit without a mask (as in the Triton kernel).
        rows = v.reshape(-1, 9) if watertight else torch.cat([v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]], 1)
        self.tri_rows = torch.where(kernels.degenerate_triangles(v)[:, None], float("nan"), rows).contiguous()
        dynamic = options.compile_dynamic
        self._slab = compiled_slab_test(dynamic) if self.compiled else None
        self._leaf = compiled_leaf_test(dynamic) if self.compiled else None

    @property
    def num_triangles(self) -> int:
        return self.T

    @functools.cached_property
    def wide(self) -> WideBVH:
        """The ``width``-wide collapse of the tree, built on first use."""
        return collapse(self.bvh, self.v, self.width)

    def triangle_test(self, o, d, j):
        """(t, b1, b2) of rays o, d (..., 3) against leaf-order triangles j (...)."""
        return kernels.ray_triangle_rows(o, d, self.tri_rows, j, self.watertight)

    def query(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor | None = None, any_hit: bool = False
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rays o, d (N, 3) -> (t (N,), tri (N,) int64 original id or -1, bary (N, 2)).

        Closest hit within (0, t_max) (t_max None: unbounded). With ``any_hit`` the ray
        stops at its first hit found (t and tri then name *a* hit, not the closest).
        """
        best_t, best_j, best_b = wavefront_query(self, self.wide, o, d, t_max, any_hit, probe=self.probe,
                                                 dense=self.dense, slab=self._slab, leaf=self._leaf)
        return self.finish(best_t, best_j, best_b, t_max)

    def finish(self, best_t, best_j, best_b, t_max):
        """Leaf-order triangle index -> original id; t back to inf where nothing was hit."""
        hit = best_j >= 0
        tri = torch.where(hit, self.bvh.prim_index[best_j.clamp_min(0)], -1)
        if t_max is not None:
            best_t = torch.where(hit, best_t, float("inf"))
        return best_t, tri, best_b


class BVHIntersector:
    """The :class:`~torchpt.geometry.queries.Intersector` over a BVH of triangles and the spheres.

    ``tris``: anything with :meth:`TriangleBVH.query`'s contract and ``num_triangles``
    (a :class:`TriangleBVH`, or the Triton kernel's
    :class:`~torchpt.geometry.bvh_triton.TritonTriangles`), or None without triangles;
    ``spheres``: the shared brute-force :class:`~torchpt.geometry.spheres.SphereSet`, or
    None. ``chunk`` bounds the rays traversed at once (the traversal state is per ray).
    """

    def __init__(self, tris, spheres: SphereSet | None, chunk: int = 1 << 20) -> None:
        self.tris = tris
        self.num_triangles = 0 if tris is None else int(tris.num_triangles)
        self.spheres = spheres
        self.chunk = int(chunk)
        # The torch traversal loops until its last ray is done, a host sync per step.
        self.capturable = tris is None

    @classmethod
    def from_scene(cls, scene, watertight: bool = False, options: TracerOptions = TracerOptions(),
                   compiled: bool = False, chunk: int = 1 << 20, **build_kw) -> "BVHIntersector":
        """The torch BVH over ``scene``'s world-space triangles, and its spheres."""
        tri = scene.triangles
        tris = None
        if tri is not None and len(tri):
            tris = TriangleBVH(tri.vertices, watertight=watertight, options=options, compiled=compiled, **build_kw)
        return cls(tris, SphereSet.from_scene(scene), chunk)

    @property
    def bvh(self) -> BVH | None:
        return None if self.tris is None else self.tris.bvh

    def _run(self, o, d, t_max, any_hit):
        return self._chunked(lambda o_, d_, t_: self.tris.query(o_, d_, t_, any_hit), o, d, t_max)

    def _chunked(self, fn, o, d, t_max):
        """fn(o, d, t_max) over chunks of ``chunk`` rays, its outputs (a tensor or a tuple
        of them) concatenated."""
        c = self.chunk
        outs = [fn(o[i:i + c], d[i:i + c], None if t_max is None else t_max[i:i + c])
                for i in range(0, o.shape[0], c)]
        if len(outs) == 1:
            return outs[0]
        if isinstance(outs[0], torch.Tensor):
            return torch.cat(outs)
        return tuple(torch.cat(x) for x in zip(*outs))

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch:
        best = HitBatch.empty(origin.shape[0], origin.device, origin.dtype)
        if origin.shape[0] == 0:
            return best
        if self.tris is not None:
            t, tri, bary = self._run(origin, direction, None, False)
            best = HitBatch(t=t, prim=tri, bary=bary)
        if self.spheres is not None:
            best = self.spheres.merge_closest(best, origin, direction, self.num_triangles)
        return best

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """True where something lies strictly between the origin and ``t_max`` (N,)."""
        n = origin.shape[0]
        occluded = getattr(self.tris, "occluded", None)  # a kernel's mask-only any-hit
        if n == 0 or self.tris is None:  # (allocated only here: one launch less per shadow batch)
            hit = torch.zeros(n, dtype=torch.bool, device=origin.device)
        elif occluded is None:
            hit = self._run(origin, direction, t_max, True)[1] >= 0
        else:
            hit = self._chunked(occluded, origin, direction, t_max)
        if self.spheres is not None and n:
            hit = hit | self.spheres.occluded(origin, direction, t_max)
        return hit
