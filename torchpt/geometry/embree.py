"""Embree backend (CPU) through ``embreex``: triangles in Embree, spheres in :class:`SphereSet`.

Embree's ``u, v`` are the barycentrics of the second and third corners, the same
(b1, b2) convention as :func:`torchpt.geometry.kernels.ray_triangle` (checked in
``tests/geometry/test_embree.py``). Embree works in float32; results are cast back to
the rays' dtype. A miss comes back as ``tfar = 1e37`` / ``primID = -1`` and is mapped to
``inf`` / ``-1``.
"""

from __future__ import annotations

import numpy as np
import torch

from torchpt.geometry.spheres import SphereSet
from torchpt.native import thread_pool
from torchpt.rays import HitBatch


def available() -> bool:
    try:
        import embreex.mesh_construction  # noqa: F401
        import embreex.rtcore_scene  # noqa: F401
    except Exception:
        return False
    return True


# Rays per thread below which a query runs on the calling thread: a thread hand-off
# costs tens of microseconds, about what Embree needs for ten thousand rays.
MIN_RAYS_PER_THREAD = 1 << 14


class EmbreeTriangles:
    """An Embree scene over triangles ``vertices`` (T, 3, 3); numpy float32 in and out.

    embreex traces a call's rays one after another on the calling thread, releasing the
    GIL while it does, so a large query is split into contiguous chunks run on as many
    threads as torch uses (``torch.get_num_threads()``, the intra-op threads of the
    render): the CPU's other cores would otherwise idle while Embree works. Results do
    not depend on the split (each ray is traced alone).
    """

    def __init__(self, vertices: torch.Tensor) -> None:
        from embreex import mesh_construction, rtcore_scene
        self.scene = rtcore_scene.EmbreeScene()
        v = np.ascontiguousarray(vertices.detach().cpu().numpy(), dtype=np.float32)
        self.mesh = mesh_construction.TriangleMesh(self.scene, v)
        # The first query commits (builds) the scene; done here, once, so that threads
        # never race to build it.
        self.scene.run(np.zeros((1, 3), np.float32), np.array([[0.0, 0.0, 1.0]], np.float32))

    def chunks(self, n: int) -> np.ndarray | None:
        """Chunk boundaries (k + 1,) for n rays, or None to run on this thread."""
        k = min(torch.get_num_threads(), n // MIN_RAYS_PER_THREAD)
        return np.linspace(0, n, k + 1).astype(np.int64) if k > 1 else None

    def _run(self, arrays: tuple[np.ndarray, ...], **kw) -> list:
        """``scene.run(*arrays, **kw)`` (with ``dists`` the third array, if any) per chunk,
        in order: one result for a small query."""
        def run(parts):
            return self.scene.run(parts[0], parts[1], **({"dists": parts[2]} if len(parts) > 2 else {}), **kw)

        b = self.chunks(arrays[0].shape[0])
        if b is None:
            return [run(arrays)]
        return list(thread_pool(len(b) - 1).map(
            lambda i: run(tuple(a[b[i]:b[i + 1]] for a in arrays)), range(len(b) - 1)))

    def closest(self, o: np.ndarray, d: np.ndarray) -> dict:
        """o, d (N, 3) float32 -> embreex's dict: tfar, primID, u, v (each (N,))."""
        parts = self._run((o, d), output=1)
        return parts[0] if len(parts) == 1 else {key: np.concatenate([p[key] for p in parts])
                                                 for key in ("tfar", "primID", "u", "v")}

    def occluded(self, o: np.ndarray, d: np.ndarray, t_max: np.ndarray) -> np.ndarray:
        """(N,) bool: some triangle lies within [0, t_max]."""
        return np.concatenate(self._run((o, d, t_max), query="OCCLUDED")) != -1


def _np32(x: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)


class EmbreeIntersector:
    """:class:`~torchpt.geometry.queries.Intersector` backed by Embree (CPU tensors): the
    triangles of ``tris`` (or None) and the shared brute-force ``spheres`` (or None)."""

    def __init__(self, tris: EmbreeTriangles | None, spheres: SphereSet | None, num_triangles: int) -> None:
        self.tris = tris
        self.num_triangles = int(num_triangles)
        self.spheres = spheres

    @classmethod
    def from_scene(cls, scene) -> "EmbreeIntersector":
        tri = scene.triangles
        n = 0 if tri is None else len(tri)
        return cls(EmbreeTriangles(tri.vertices) if n else None, SphereSet.from_scene(scene), n)

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch:
        n, dev, dt = origin.shape[0], origin.device, origin.dtype
        best = HitBatch.empty(n, dev, dt)
        if n == 0:
            return best
        if self.tris is not None:
            r = self.tris.closest(_np32(origin), _np32(direction))
            prim = torch.from_numpy(r["primID"].astype(np.int64)).to(dev)
            hit = prim >= 0
            t = torch.from_numpy(r["tfar"]).to(dev, dt)
            bary = torch.from_numpy(np.stack([r["u"], r["v"]], 1)).to(dev, dt)
            best = HitBatch(t=torch.where(hit, t, float("inf")), prim=prim,
                            bary=torch.where(hit[:, None], bary, 0.0))
        if self.spheres is not None:
            best = self.spheres.merge_closest(best, origin, direction, self.num_triangles)
        return best

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        n = origin.shape[0]
        hit = torch.zeros(n, dtype=torch.bool, device=origin.device)
        if n == 0:
            return hit
        if self.tris is not None:
            # Embree accepts t <= tfar; ours is strict, so hand it the float just below t_max.
            tm = np.nextafter(_np32(t_max), np.float32(0))
            tm = np.where(np.isfinite(tm), tm, np.float32(3e38)).astype(np.float32)
            hit = torch.from_numpy(self.tris.occluded(_np32(origin), _np32(direction), tm)).to(origin.device)
        if self.spheres is not None:
            hit = hit | self.spheres.occluded(origin, direction, t_max)
        return hit
