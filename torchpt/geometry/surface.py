"""From hits to surfaces: position, normals, material and uv at each hit point."""

from __future__ import annotations

import math

import torch

from torchpt.rays import rows, HitBatch, SurfaceBatch
from torchpt.scene import Scene


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-30)


class SurfaceEvaluator:
    """Computes :class:`SurfaceBatch` for hit rays; knows the scene's packed primitives."""

    def __init__(self, scene: Scene, tangents: bool = False) -> None:
        self.want_tangents = tangents
        tri = scene.triangles
        self.num_triangles = 0 if tri is None else len(tri)
        self.has_triangles = self.num_triangles > 0
        if self.has_triangles:
            v = tri.vertices
            self.v0, self.e1, self.e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
            self.tri_ng = _normalize(torch.linalg.cross(self.e1, self.e2))
            self.tri_n = tri.normals
            self.tri_uv = tri.uvs
            self.tri_mat = tri.material
            self.tri_tan = tri.tangents
        sph = scene.spheres
        self.has_spheres = sph is not None and len(sph) > 0
        if self.has_spheres:
            self.s_A, self.s_b = sph.to_object[:, :, :3], sph.to_object[:, :, 3]
            self.s_W, self.s_c = sph.to_world[:, :, :3], sph.to_world[:, :, 3]
            self.s_mat = sph.material
            self.s_sign = torch.where(torch.linalg.det(self.s_W) < 0, -1.0, 1.0).to(self.s_W.dtype)

    def __call__(self, origin: torch.Tensor, direction: torch.Tensor, hit: HitBatch) -> SurfaceBatch:
        """Surfaces of rays that hit (every ``hit.prim`` must be >= 0). Shapes (N, ...)."""
        prim = hit.prim
        if self.has_triangles and self.has_spheres:
            # Triangles for every row (cheap gathers), the sphere branch (object-space
            # transforms, trigonometry) only for the rows that hit a sphere.
            p, ng, ns, mat, uv, tan = self._triangles(prim.clamp(0, self.num_triangles - 1), hit.bary)
            idx = (prim >= self.num_triangles).nonzero().squeeze(1)
            if idx.numel():
                sp = self._spheres(rows(origin, idx), rows(direction, idx), rows(hit.t, idx),
                                   rows(prim, idx) - self.num_triangles)
                p, ng, ns, mat, uv = (a.index_copy(0, idx, b) for a, b in zip((p, ng, ns, mat, uv), sp[:5]))
                if tan is not None:
                    tan = tan.index_copy(0, idx, sp[5])
        elif self.has_triangles:
            p, ng, ns, mat, uv, tan = self._triangles(prim.clamp(0, self.num_triangles - 1), hit.bary)
        else:
            p, ng, ns, mat, uv, tan = self._spheres(origin, direction, hit.t, prim.clamp_min(0))
        front = (direction * ng).sum(-1) < 0
        return SurfaceBatch(position=p, geo_normal=ng, shading_normal=ns, front_face=front, material=mat, uv=uv,
                            tangent=tan)

    def _triangles(self, tri: torch.Tensor, bary: torch.Tensor):
        b1, b2 = bary[:, 0:1], bary[:, 1:2]
        # From barycentrics, not o + t d: the error then scales with the vertices only.
        p = rows(self.v0, tri) + b1 * rows(self.e1, tri) + b2 * rows(self.e2, tri)
        ng = rows(self.tri_ng, tri)
        if self.tri_n is not None:
            n = rows(self.tri_n, tri)
            ns = _normalize((1 - b1 - b2) * n[:, 0] + b1 * n[:, 1] + b2 * n[:, 2])
            # An interpolated normal pointing into the surface would leak light: fall back.
            ns = torch.where(((ns * ng).sum(-1, keepdim=True) > 0), ns, ng)
        else:
            ns = ng
        if self.tri_uv is not None:
            uvc = rows(self.tri_uv, tri)
            uv = (1 - b1 - b2) * uvc[:, 0] + b1 * uvc[:, 1] + b2 * uvc[:, 2]
        else:
            uv = torch.cat([b1, b2], dim=-1)
        tan = None
        if self.want_tangents:
            if self.tri_tan is not None:
                tc = self.tri_tan[tri]
                tan = (1 - b1 - b2) * tc[:, 0] + b1 * tc[:, 1] + b2 * tc[:, 2]
                tan = torch.cat([tan[:, :3], torch.where(tc[:, 0, 3:] < 0, -1.0, 1.0).to(tan.dtype)], -1)
            else:
                tan = torch.zeros(tri.shape[0], 4, device=tri.device, dtype=p.dtype)
        return p, ng, ns, self.tri_mat[tri], uv, tan

    def _spheres(self, o: torch.Tensor, d: torch.Tensor, t: torch.Tensor, s: torch.Tensor):
        A, b = rows(self.s_A, s), rows(self.s_b, s)
        tt = torch.where(torch.isfinite(t), t, torch.zeros_like(t))
        po = torch.einsum("nij,nj->ni", A, o + tt[:, None] * d) + b
        po = po * (0.5 / po.norm(dim=-1, keepdim=True).clamp_min(1e-30))  # reproject onto the sphere
        p = torch.einsum("nij,nj->ni", rows(self.s_W, s), po) + rows(self.s_c, s)
        # Normals map by the inverse transpose of to_world, i.e. the transpose of to_object.
        ng = _normalize(torch.einsum("nji,nj->ni", A, po))
        u = 0.5 + torch.atan2(po[:, 0], po[:, 2]) / (2 * math.pi)
        v = 0.5 + torch.asin((2 * po[:, 1]).clamp(-1, 1)) / math.pi
        tan = None
        if self.want_tangents:  # dP/du of the lat-long map: along (z, 0, -x) in object space
            t_obj = torch.stack([po[:, 2], torch.zeros_like(po[:, 0]), -po[:, 0]], -1)
            tan = torch.cat([torch.einsum("nij,nj->ni", self.s_W[s], t_obj), self.s_sign[s][:, None]], -1)
        return p, ng, ng, self.s_mat[s], torch.stack([u, v], -1), tan
