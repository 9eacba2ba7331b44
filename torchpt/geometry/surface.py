"""From hits to surfaces: position, normals, material and uv at each hit point.

Primitive ids: world-space triangles, then spheres, then the triangles of instances
(``Scene.instances``), whose object-space attributes are mapped to world space here:
points by ``to_world``, normals by its inverse transpose, tangents by its linear part.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from torchpt.compiling import compiled_or_eager
from torchpt.fused.triangle_surfaces import TriangleSurfaces
from torchpt.geometry.transforms import det3, face_normals
from torchpt.rays import rows, HitBatch, SurfaceBatch
from torchpt.scene import Scene
from torchpt.vector import dot, matvec


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-30)


def _lerp(c: torch.Tensor, b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """Per-corner values c (N, 3, ...) at barycentrics (b1, b2) (N, 1)."""
    return (1 - b1 - b2) * c[:, 0] + b1 * c[:, 1] + b2 * c[:, 2]


def _shading(ng, normals, uvs, b1, b2):
    """Shading normal and uv from per-corner normals (N, 3, 3) and uvs (N, 3, 2), either None."""
    ns = ng
    if normals is not None:
        ns = _normalize(_lerp(normals, b1, b2))
        # An interpolated normal pointing into the surface would leak light: fall back.
        ns = torch.where((dot(ns, ng) > 0)[..., None], ns, ng)
    uv = torch.cat([b1, b2], dim=-1) if uvs is None else _lerp(uvs, b1, b2)
    return ns, uv


class SurfaceEvaluator:
    """Computes :class:`SurfaceBatch` for hit rays; knows the scene's packed primitives.

    ``compiled`` runs the triangle and sphere evaluations through ``torch.compile``
    (gathers, interpolation and normalisation fused; the caller decides where that
    pays, see :func:`torchpt.compiling.compiles_ray_query`). ``fixed_shapes``: a scene of
    triangles and spheres evaluates both for every row and merges them by a mask, with no
    host sync (the tracer's CUDA path); instanced scenes still gather their rows."""

    def __init__(self, scene: Scene, tangents: bool = False, compiled: bool = False,
                 track_rays: bool = False, dynamic: bool | None = True, fixed_shapes: bool = False,
                 fused: bool | None = None) -> None:
        self.want_tangents = tangents
        self.fixed_shapes = bool(fixed_shapes)
        self.compiled = bool(compiled)
        if compiled:
            self._triangles = compiled_or_eager(self._triangles, "the surface evaluation", dynamic)
            self._spheres = compiled_or_eager(self._spheres, "the surface evaluation", dynamic)
        tri = scene.triangles
        self.num_triangles = 0 if tri is None else len(tri)
        self.has_triangles = self.num_triangles > 0
        if self.has_triangles:
            v = tri.vertices
            self.v0, self.e1, self.e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
            self.tri_ng = face_normals(v)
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
            self.s_sign = torch.where(det3(self.s_W) < 0, -1.0, 1.0).to(self.s_W.dtype)
        # Vertices that require grad (or rays that do, from a camera pose): the hit's
        # barycentrics get the derivative of the ray-triangle intersection, so the hit
        # point moves as the intersection of the same ray with the moved triangle does.
        self.tracks_hits = self.has_triangles and (tri.vertices.requires_grad or bool(track_rays))
        # Triangle hits in one pass per row (``fused``: TracerOptions.fused; Triton on
        # CUDA, compiled or not, C on the CPU), where no tangent or derivative is wanted.
        self.fused_triangles = None
        backend = (TriangleSurfaces.takes(tri.vertices.device, tri.vertices.dtype, interpreter_ok=fused is True)
                   if self.has_triangles and fused is not False else None)
        if (backend is not None and not tangents and not self.tracks_hits
                and not any(t is not None and t.requires_grad for t in (tri.vertices, tri.normals, tri.uvs))):
            self.fused_triangles = TriangleSurfaces(self.v0, self.e1, self.e2, self.tri_ng, self.tri_n,
                                                    self.tri_uv, self.tri_mat, backend=backend)
            self._triangles = self.fused_triangles
        inst = scene.instances
        self.base = scene.num_flat_prims
        self.has_instances = inst is not None and len(inst) > 0
        if self.has_instances:
            v = inst.vertices
            self.i_v0, self.i_e1, self.i_e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
            self.i_ng = face_normals(v)
            self.i_n, self.i_uv, self.i_tan, self.i_mat = inst.normals, inst.uvs, inst.tangents, inst.face_material
            self.i_offset, self.i_first = inst.offset, inst.start[inst.mesh]
            self.i_override = inst.material
            self.i_W, self.i_c = inst.to_world[:, :, :3], inst.to_world[:, :, 3]
            self.i_A = inst.to_object[:, :, :3]
            # A mirroring map turns the edges' winding: the world geometric normal is the
            # cross product of the world edges, as for flattened triangles.
            self.i_sign = torch.where(det3(self.i_W) < 0, -1.0, 1.0).to(self.i_W.dtype)

    def __call__(self, origin: torch.Tensor, direction: torch.Tensor, hit: HitBatch) -> SurfaceBatch:
        """Surfaces of rays that hit (every ``hit.prim`` must be >= 0). Shapes (N, ...)."""
        if self.tracks_hits:
            hit = dataclasses.replace(hit, bary=self._tracked_bary(origin, direction, hit))
        if self.has_instances:
            p, ng, ns, mat, uv, tan = self._with_instances(origin, direction, hit)
        else:
            p, ng, ns, mat, uv, tan = self._flat(origin, direction, hit)
        front = dot(direction, ng) < 0
        return SurfaceBatch(position=p, geo_normal=ng, shading_normal=ns, front_face=front, material=mat, uv=uv,
                            tangent=tan)

    def _tracked_bary(self, origin: torch.Tensor, direction: torch.Tensor, hit: HitBatch) -> torch.Tensor:
        """``hit.bary`` (N, 2), its values unchanged (so the paths are those of the ray
        query), with the derivative of Möller–Trumbore's barycentrics in the world-space
        triangle's vertices, the ray's origin and its direction. Only interior terms:
        which triangle is hit (visibility, silhouettes) is not differentiated."""
        on = (hit.prim >= 0) & (hit.prim < self.num_triangles)
        tri = hit.prim.clamp(0, self.num_triangles - 1)
        v0, e1, e2 = rows(self.v0, tri), rows(self.e1, tri), rows(self.e2, tri)
        pvec = torch.linalg.cross(direction, e2, dim=-1)
        det = dot(e1, pvec)
        ok = on & (det.detach().abs() > 1e-30)
        inv = 1.0 / torch.where(ok, det, 1.0)  # guarded: 0 * inf in the backward would be NaN
        tvec = origin - v0
        qvec = torch.linalg.cross(tvec, e1, dim=-1)
        f = torch.stack([dot(tvec, pvec) * inv, dot(direction, qvec) * inv], -1)
        ok = ok[:, None] & torch.isfinite(f.detach())
        return hit.bary.detach() + torch.where(ok, f - f.detach(), 0.0)

    def _flat(self, origin: torch.Tensor, direction: torch.Tensor, hit: HitBatch):
        """(position, geo normal, shading normal, material, uv, tangent) on world triangles and spheres."""
        prim = hit.prim
        if self.has_triangles and self.has_spheres:
            # Triangles for every row (cheap gathers), the sphere branch (object-space
            # transforms, trigonometry) only for the rows that hit a sphere.
            p, ng, ns, mat, uv, tan = self._triangles(prim.clamp(0, self.num_triangles - 1), hit.bary)
            if self.fixed_shapes:  # the sphere branch for every row too, merged by a mask: no host sync
                on = prim >= self.num_triangles
                sp = self._spheres(origin, direction, hit.t, (prim - self.num_triangles).clamp_min(0))
                p, ng, ns, mat, uv = (torch.where(on[:, None] if a.dim() > 1 else on, b, a)
                                      for a, b in zip((p, ng, ns, mat, uv), sp[:5]))
                if tan is not None:
                    tan = torch.where(on[:, None], sp[5], tan)
                return p, ng, ns, mat, uv, tan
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
        return p, ng, ns, mat, uv, tan

    def _with_instances(self, origin: torch.Tensor, direction: torch.Tensor, hit: HitBatch):
        """:meth:`_flat` for rows below ``base`` (and misses), :meth:`_instances` for the rest."""
        prim = hit.prim
        idx = (prim >= self.base).nonzero().squeeze(1)
        flat = (prim < self.base).nonzero().squeeze(1)
        n = prim.shape[0]
        ip = rows(prim, idx) - self.base
        p, ng, ns, mat, uv, tan = self._instances(ip, rows(hit.bary, idx))
        out = [torch.zeros((n,) + a.shape[1:], dtype=a.dtype, device=a.device).index_copy(0, idx, a)
               if a is not None else None for a in (p, ng, ns, mat, uv, tan)]
        if flat.numel() and (self.has_triangles or self.has_spheres):
            fl = self._flat(rows(origin, flat), rows(direction, flat), hit.select(flat))
            out = [a.index_copy(0, flat, b) if a is not None else None for a, b in zip(out, fl)]
        return tuple(out)

    def _instances(self, ip: torch.Tensor, bary: torch.Tensor):
        """Surfaces at instance primitives ``ip`` (relative to ``base``): object-space attributes
        interpolated as for flat triangles, then mapped to world space."""
        k = torch.searchsorted(self.i_offset, ip, right=True) - 1
        tri = rows(self.i_first, k) + ip - rows(self.i_offset, k)
        b1, b2 = bary[:, 0:1], bary[:, 1:2]
        W, A = rows(self.i_W, k), rows(self.i_A, k)
        p_obj = rows(self.i_v0, tri) + b1 * rows(self.i_e1, tri) + b2 * rows(self.i_e2, tri)
        p = torch.einsum("nij,nj->ni", W, p_obj) + rows(self.i_c, k)
        # Normals map by the inverse transpose of to_world: the transpose of to_object.
        normal = lambda x: _normalize(torch.einsum("nji,n...j->n...i", A, x))  # noqa: E731
        ng = normal(rows(self.i_ng, tri)) * rows(self.i_sign, k)[:, None]
        # Corner normals mapped one by one, as the flattened mesh stores them.
        ns, uv = _shading(ng, None if self.i_n is None else normal(rows(self.i_n, tri)),
                          None if self.i_uv is None else rows(self.i_uv, tri), b1, b2)
        tan = None
        if self.want_tangents:
            if self.i_tan is not None:
                tc = rows(self.i_tan, tri)
                # Tangents lie in the surface: they map by to_world's linear part, per corner.
                t_w = torch.einsum("nij,ncj->nci", W, tc[..., :3])
                t_w = t_w / t_w.norm(dim=-1, keepdim=True).clamp_min(1e-30)
                tan = _lerp(t_w, b1, b2)
                sign = torch.where(tc[:, 0, 3:] < 0, -1.0, 1.0).to(tan.dtype) * rows(self.i_sign, k)[:, None]
                tan = torch.cat([tan, sign], -1)
            else:
                tan = torch.zeros(tri.shape[0], 4, device=tri.device, dtype=p.dtype)
        override = rows(self.i_override, k)
        mat = torch.where(override >= 0, override, rows(self.i_mat, tri))
        return p, ng, ns, mat, uv, tan

    def _triangles(self, tri: torch.Tensor, bary: torch.Tensor):
        b1, b2 = bary[:, 0:1], bary[:, 1:2]
        # From barycentrics, not o + t d: the error then scales with the vertices only.
        p = rows(self.v0, tri) + b1 * rows(self.e1, tri) + b2 * rows(self.e2, tri)
        ng = rows(self.tri_ng, tri)
        ns, uv = _shading(ng, None if self.tri_n is None else rows(self.tri_n, tri),
                          None if self.tri_uv is None else rows(self.tri_uv, tri), b1, b2)
        tan = None
        if self.want_tangents:
            if self.tri_tan is not None:
                tc = self.tri_tan[tri]
                tan = _lerp(tc, b1, b2)
                tan = torch.cat([tan[:, :3], torch.where(tc[:, 0, 3:] < 0, -1.0, 1.0).to(tan.dtype)], -1)
            else:
                tan = torch.zeros(tri.shape[0], 4, device=tri.device, dtype=p.dtype)
        return p, ng, ns, self.tri_mat[tri], uv, tan

    def _spheres(self, o: torch.Tensor, d: torch.Tensor, t: torch.Tensor, s: torch.Tensor):
        A, b = rows(self.s_A, s), rows(self.s_b, s)
        tt = torch.where(torch.isfinite(t), t, 0.0)
        # Products written out (not einsums) so that compile: true fuses them.
        po = matvec(A, o + tt[:, None] * d) + b
        po = po * (0.5 / po.norm(dim=-1, keepdim=True).clamp_min(1e-30))  # reproject onto the sphere
        W = rows(self.s_W, s)
        p = matvec(W, po) + rows(self.s_c, s)
        # Normals map by the inverse transpose of to_world, i.e. the transpose of to_object.
        ng = _normalize(matvec(A.transpose(1, 2), po))
        u = 0.5 + torch.atan2(po[:, 0], po[:, 2]) / (2 * math.pi)
        v = 0.5 + torch.asin((2 * po[:, 1]).clamp(-1, 1)) / math.pi
        tan = None
        if self.want_tangents:  # dP/du of the lat-long map: along (z, 0, -x) in object space
            t_obj = torch.stack([po[:, 2], torch.zeros_like(po[:, 0]), -po[:, 0]], -1)
            tan = torch.cat([matvec(W, t_obj), rows(self.s_sign, s)[:, None]], -1)
        return p, ng, ng, rows(self.s_mat, s), torch.stack([u, v], -1), tan
