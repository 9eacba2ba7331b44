"""Emitters for next-event estimation: light selection by power and point sampling.

Every primitive with an emitter material, or with any material of non-zero emission
(an emissive glTF mesh), is a light. One is chosen with probability
proportional to its emitted power (area x luminance), through a CDF searched on the
device. Then a point on it is sampled:

- triangles (and so cubes and emissive meshes): uniformly by area;
- spheres under a uniform scale, seen from outside: uniformly in the visible cone
  (the spherical cap), the lowest-variance choice;
- ellipsoids, or a shading point inside the sphere: uniformly by area in object
  space, with the exact Jacobian of the affine map.

All pdfs are returned in solid angle at the shading point. ``pdf`` evaluates the
same density for a direction that BSDF sampling found, for MIS.

Closed convex emitters (a cube light, a convex emissive mesh of up to
``MAX_CULLED_GROUP`` triangles) are one *light group*: the group is chosen by its
power, then one of its triangles that faces the shading point, by power. From outside
a convex solid the faces turned away are hidden behind the solid itself, so they
would only waste shadow rays (the Cornell box's cube light pokes through the ceiling:
its top face is 42 % of its area and never visible). From inside (no face turned
towards the point) every face is a candidate, as emission is two-sided.

An :class:`~torchpt.environment.Environment` (``scene.background``) is one more
light: it is chosen with probability ``p_env`` (from its estimated power against the
emitters', kept within [0.1, 0.9] when both exist), then sampled by its own
luminance distribution; ``env_pdf`` gives the density of a direction that escaped.
Emitters with an emission texture are selected by area x luminance of emission x the
texture's mean colour, and a sampled point's radiance is looked up at its uv.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from torchpt.environment import Environment
from torchpt.vector import dot, matvec, matvec_transposed, sqrt_clamped
from torchpt.geometry.transforms import det3
from torchpt.rays import rows

from torchpt.materials.registry import EMITTER
from torchpt.sampling import orthonormal_basis
from torchpt.scene import Scene


def luminance(rgb: torch.Tensor) -> torch.Tensor:
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722


@dataclass
class LightSample:
    """direction (N, 3) unit, towards the light; distance (N,) to the sampled point;
    radiance (N, 3) emitted towards the shading point; pdf (N,) in solid angle
    (0 where the sample is invalid); prim (N,) global primitive id."""

    direction: torch.Tensor
    distance: torch.Tensor
    radiance: torch.Tensor
    pdf: torch.Tensor
    prim: torch.Tensor


MAX_CULLED_GROUP = 64   # triangles; larger convex emitters are sampled by power alone
MAX_PLANES = 8          # distinct face planes of a culled group (2^P table rows)
MAX_CULLED_GROUPS = 64


# Alias tables hold probabilities on a grid of 2^-ALIAS_BITS: the table a distribution
# gets is then the same for any two within round-off of each other (light powers from
# float32 areas, a light's emission scaled), so that with a fixed seed the image is a
# continuous function of the emission. (Vose's pairing flips when a leftover lands a
# hair above or below 1, moving whole columns of samples to other faces.)
ALIAS_BITS = 20


def _alias_columns(q: list[int]) -> tuple[list[int], list[int], int]:
    """Vose's pairing of integer weights q (K,) in exact arithmetic: (kept share of each
    column in units of 1/total, alias of each column, total)."""
    K = len(q)
    total = sum(q)
    if total == 0:
        return [1] * K, list(range(K)), 0
    scaled = [v * K for v in q]  # column k holds scaled[k] / total of a unit column
    prob, alias = [total] * K, list(range(K))
    small = [k for k in range(K) if scaled[k] < total]
    large = [k for k in range(K) if scaled[k] >= total]
    while small and large:
        s_, l_ = small.pop(), large[-1]
        prob[s_], alias[s_] = scaled[s_], l_
        scaled[l_] -= total - scaled[s_]
        if scaled[l_] < total:
            small.append(large.pop())
    # Exact arithmetic leaves no leftovers, except when every column is small (impossible)
    # or a zero-probability column has no large one left to point at.
    for k in small:
        if q[k] == 0:
            prob[k], alias[k] = 0, max(range(K), key=q.__getitem__)
    return prob, alias, total


def _alias_rows(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Walker/Vose alias tables of the distributions p (R, K) (rows summing to 1), built
    in exact integer arithmetic on p rounded to multiples of 2^-ALIAS_BITS (a positive p
    keeps at least one): (threshold (R, K) float64, alias (R, K) int64, pmf (R, K)
    float64), where pmf is the rounded distribution the table samples exactly (use it,
    not p, as the selection pdf). Column k keeps itself when the uniform fraction is
    below threshold[k]."""
    p = np.asarray(p, dtype=np.float64)
    q = np.where(p > 0, np.maximum(1, np.rint(p * (1 << ALIAS_BITS))), 0).astype(np.int64)
    prob = np.ones(p.shape, dtype=np.float64)
    alias = np.broadcast_to(np.arange(p.shape[1]), p.shape).copy()
    pmf = np.zeros(p.shape, dtype=np.float64)
    for r, row in enumerate(q.tolist()):
        kept, al, total = _alias_columns(row)
        if total:
            prob[r], alias[r], pmf[r] = np.asarray(kept, np.float64) / total, al, np.asarray(row, np.float64) / total
    return prob, alias, pmf


def alias_table(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_alias_rows` of one distribution p (K,): (threshold, alias, pmf), each (K,)."""
    prob, alias, pmf = _alias_rows(p.detach().double().cpu().numpy()[None])
    return torch.from_numpy(prob[0]), torch.from_numpy(alias[0]), torch.from_numpy(pmf[0])


def _closed_convex_planes(v: torch.Tensor, tol: float = 1e-6):
    """The distinct face planes of triangles v (T, 3, 3) if they bound a closed convex
    solid, else None: outward unit normals (P, 3), offsets (P,), and the plane of each
    triangle (T,) int64.

    Closed: after welding corners that coincide (to ``tol`` of the diagonal), every
    edge is shared by exactly two triangles. Convex: no corner lies in front of any
    triangle's plane. Normals are turned outwards, away from the centroid.
    """
    pts = v.reshape(-1, 3).double()
    lo, hi = pts.amin(0), pts.amax(0)
    diag = float((hi - lo).detach().norm())
    if not diag > 0:
        return None
    q = torch.round((pts - lo) / (diag * tol)).long()
    _, vid = torch.unique(q, dim=0, return_inverse=True)
    tri = vid.reshape(-1, 3)
    edges = torch.cat([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]).sort(1).values
    _, counts = torch.unique(edges, dim=0, return_counts=True)
    if not bool((counts == 2).all()):
        return None
    vd = v.double()
    n = torch.linalg.cross(vd[:, 1] - vd[:, 0], vd[:, 2] - vd[:, 0])
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    n = torch.where(((vd[:, 0] - pts.mean(0)) * n).sum(-1, keepdim=True) < 0, -n, n)
    off = (n * vd[:, 0]).sum(-1)
    if bool((pts @ n.T - off > 1e2 * tol * diag).any()):
        return None
    # Coplanar triangles (a cube's two per face) share one plane: the first triangle
    # of each plane, in order, represents it.
    same = (((n[:, None] - n[None]).abs().amax(-1) < 1e-6)
            & ((off[:, None] - off[None]).abs() < 1e2 * tol * diag))  # (T, T)
    first = same.long().argmax(1)  # the earliest triangle in each one's plane
    first = first[first]           # (tolerances are not transitive: settle on one root)
    reps, plane_of = torch.unique(first, return_inverse=True)
    return n[reps], off[reps], plane_of


def _scene_bounds(scene: Scene):
    los, his = [], []
    if scene.triangles is not None and len(scene.triangles):
        v = scene.triangles.vertices.reshape(-1, 3)
        los.append(v.amin(0))
        his.append(v.amax(0))
    if scene.spheres is not None and len(scene.spheres):
        c = scene.spheres.to_world[:, :, 3]
        r = 0.5 * scene.spheres.to_world[:, :, :3].norm(dim=1).amax(-1, keepdim=True)
        los.append((c - r).amin(0))
        his.append((c + r).amax(0))
    if not los:
        return None, None
    return torch.stack(los).amin(0), torch.stack(his).amax(0)


class LightSampler:
    """Samples the scene's emitters. ``num_lights == 0`` means nothing to sample.

    ``masked_lookups``: emission textures look up every row under a mask (no host sync:
    the tracer's fixed-shape path) instead of gathering each texture's rows."""

    def __init__(self, scene: Scene, masked_lookups: bool = False) -> None:
        self.masked_lookups = bool(masked_lookups)
        mat = scene.materials
        device = mat.kind.device
        dtype = mat.base_color.dtype
        # Emitters, and every other material that emits (an emissive glTF/pbr mesh reflects
        # and glows): a hit on any of them gathers emission, so all are sampled.
        is_emitter = (mat.kind == EMITTER.kind) | (mat.emission.detach() > 0).any(-1)
        # Emission textures: the radiance of a sampled point is looked up at its uv; the
        # selection power uses each texture's mean colour.
        self.textures = getattr(scene, "textures", None)
        self.tex_emission = None
        # Selection by power is a sampling choice: detached, so that a gradient with respect
        # to emission is that of the radiance alone (L / pdf with pdf fixed), not biased
        # by differentiating the pdf too (see pbr_sample).
        power_emission = mat.emission.detach()
        if self.textures is not None and mat.tex_emission is not None and bool((mat.tex_emission >= 0).any()):
            self.tex_emission = mat.tex_emission
            means = torch.stack([im.detach().reshape(-1, 3).mean(0) for im in self.textures.images]).to(dtype)
            tex_mean = torch.where((mat.tex_emission >= 0)[:, None], means[mat.tex_emission.clamp_min(0)],
                                   1.0)
            power_emission = power_emission * tex_mean
        self.num_triangles = 0 if scene.triangles is None else len(scene.triangles)
        n_prims = self.num_triangles + (0 if scene.spheres is None else len(scene.spheres))
        power = torch.zeros(n_prims, device=device, dtype=dtype)
        self.area = torch.zeros(n_prims, device=device, dtype=dtype)
        dropped = 0
        if self.num_triangles:
            v = scene.triangles.vertices
            area = 0.5 * torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]).norm(dim=-1)
            tri_em = is_emitter[scene.triangles.material]
            self.area[: self.num_triangles] = area
            power[: self.num_triangles] = torch.where(tri_em, area * luminance(power_emission[scene.triangles.material]), 0.0)
            self.tri_mat = scene.triangles.material
            self.tri_uv = scene.triangles.uvs
        if scene.spheres is not None and len(scene.spheres):
            sph = scene.spheres
            A = sph.to_world[:, :, :3]
            self.s_W, self.s_c = A, sph.to_world[:, :, 3]
            self.s_Ainv = sph.to_object[:, :, :3]
            self.s_det = det3(A.double()).abs().to(dtype)
            # Uniform scale <=> A^T A = s^2 I: then the visible-cap sampler applies.
            ata = A.transpose(1, 2) @ A
            s2 = ata.diagonal(dim1=1, dim2=2).mean(-1)
            self.s_radius = 0.5 * s2.sqrt()
            eye = torch.eye(3, device=device, dtype=dtype)
            self.s_uniform = ((ata - s2[:, None, None] * eye).abs().amax(dim=(1, 2)) <= 1e-5 * s2)
            # Surface area of the ellipsoid (Knud Thomsen's formula); only used for selection.
            # A few 3x3 maps: on the CPU, as a GPU's SVD would load a solver library first.
            sv = torch.linalg.svdvals(A.double().cpu()).to(device, dtype) * 0.5
            p = 1.6075
            a, b, c = sv[:, 0] ** p, sv[:, 1] ** p, sv[:, 2] ** p
            s_area = 4 * math.pi * ((a * b + a * c + b * c) / 3) ** (1 / p)
            self.area[self.num_triangles:] = s_area
            s_em = is_emitter[sph.material]
            power[self.num_triangles:] = torch.where(s_em, s_area * luminance(power_emission[sph.material]), 0.0)
            self.sph_mat = sph.material
        self.has_spheres = scene.spheres is not None and len(scene.spheres) > 0
        self.inv_area = 1.0 / self.area.clamp_min(1e-30)  # for the area pdf of hit points
        emitting = power > 0
        # Lights of zero area or zero emission can never be hit or sampled: drop them.
        prim_is_emitter = torch.zeros(n_prims, dtype=torch.bool, device=device)
        if self.num_triangles:
            prim_is_emitter[: self.num_triangles] = is_emitter[scene.triangles.material]
        if self.has_spheres:
            prim_is_emitter[self.num_triangles:] = is_emitter[scene.spheres.material]
        dropped = int((prim_is_emitter & ~emitting).sum())
        if dropped:
            warnings.warn(f"{scene.name}: {dropped} emitter primitive(s) with zero area or zero emission "
                          "cannot be sampled and were dropped from light sampling")
        self.dropped = dropped
        self.light_prims = emitting.nonzero().squeeze(1)
        self.num_area_lights = int(self.light_prims.numel())
        # Which primitive kinds actually carry lights: the other branch is never evaluated.
        self.tri_lights = bool((self.light_prims < self.num_triangles).any())
        self.sphere_lights = bool((self.light_prims >= self.num_triangles).any())
        total = power.sum()
        # -- the environment ---------------------------------------------------------------------
        env = getattr(scene, "background", None)
        self.env = env if isinstance(env, Environment) and env.mean_luminance() > 0 else None
        self.p_env = 0.0
        if self.env is not None:
            if self.num_area_lights == 0:
                self.p_env = 1.0
            else:
                lo, hi = _scene_bounds(scene)
                radius = 0.5 * float((hi - lo).detach().norm()) if lo is not None else 1.0
                env_power = self.env.mean_luminance() * 4 * math.pi * math.pi * radius * radius
                area_power = math.pi * float(total.detach())
                self.p_env = min(0.9, max(0.1, env_power / max(env_power + area_power, 1e-30)))
        self.num_lights = self.num_area_lights + (1 if self.env is not None else 0)
        pmf = power / total if self.num_area_lights else power
        self.pmf = pmf * (1.0 - self.p_env)  # (T + S,) probability of each prim (groups: of the group)
        self.emission = mat.emission
        self._build_groups(scene, power)
        self.cdf = torch.cumsum(self.group_pmf, 0) if self.num_area_lights else None

    def _build_groups(self, scene: Scene, power: torch.Tensor) -> None:
        """Light groups: a closed convex emitter object is one group, every other light
        prim a group of its own. ``group_pmf`` (G,) is selection by power and group g's
        first prim is ``group_prim[g]``.

        A culled group c has P <= ``MAX_PLANES`` distinct face planes. Which of them
        face a point is a P-bit code; for each code a table row holds the faces' pmf
        and an alias table, so choosing a face costs O(1) per ray: ``plane_n`` (C, P, 3),
        ``plane_off`` (C, P), ``code_base`` (C,), ``face_pmf``/``alias_prob``/``alias_col``
        (R, K), ``cull_prim`` (C, K) (-1 padded); every prim knows ``prim_slot`` and
        ``prim_col`` (-1: not culled).
        """
        device, dtype = power.device, power.dtype
        n_prims = power.shape[0]
        prims = self.light_prims
        # Light triangles' geometry packed (L, 13): v0, e1, e2, unit normal, area; only
        # the lights', so a large non-emissive mesh costs nothing here. (Sphere lights'
        # rows hold a clamped triangle and are never read.)
        self.light_local = torch.zeros(n_prims, dtype=torch.int64, device=device)
        self.light_local[prims] = torch.arange(prims.numel(), device=device)
        if self.tri_lights:
            lt = prims.clamp(max=self.num_triangles - 1)
            v = scene.triangles.vertices[lt]
            e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
            cross = torch.linalg.cross(e1, e2)
            ng = cross / cross.norm(dim=-1, keepdim=True).clamp_min(1e-30)
            self.tri_pack = torch.cat([v[:, 0], e1, e2, ng, self.area[lt, None]], 1)
        group_of = prims.clone()  # group key per light prim: its own id, or its group's first prim
        self.prim_slot = torch.full((n_prims,), -1, dtype=torch.int64, device=device)
        self.prim_col = torch.full((n_prims,), -1, dtype=torch.int64, device=device)
        groups = []
        if self.tri_lights and scene.triangles is not None:
            tri_light = prims[prims < self.num_triangles]
            obj = scene.triangles.object[tri_light]
            for o in torch.unique(obj).tolist():
                if len(groups) >= MAX_CULLED_GROUPS:
                    break
                members = tri_light[obj == o]
                whole = int((scene.triangles.object == o).sum())
                # The whole object must emit (a partly emissive mesh is not a solid light).
                if members.numel() < 4 or members.numel() > MAX_CULLED_GROUP or members.numel() != whole:
                    continue
                planes = _closed_convex_planes(scene.triangles.vertices[members].cpu())
                if planes is None or planes[0].shape[0] > MAX_PLANES:
                    continue
                groups.append((members, *planes))
                group_of[torch.isin(prims, members)] = members[0]
        self.culled_groups = len(groups)
        if self.culled_groups:
            C = len(groups)
            K = max(g[0].numel() for g in groups)
            P = max(g[1].shape[0] for g in groups)
            self.cull_prim = torch.full((C, K), -1, dtype=torch.int64)
            plane_n = torch.zeros(C, P, 3, dtype=torch.float64)
            plane_off = torch.ones(C, P, dtype=torch.float64)  # padding: never faces anything
            bases, pmf_rows, prob_rows, col_rows = [], [], [], []
            pw_all = power.detach().double().cpu().numpy()
            for c, (m, n, off, tri_plane) in enumerate(groups):
                k, p_c = m.numel(), n.shape[0]
                m_cpu = m.cpu()
                self.cull_prim[c, :k] = m_cpu
                plane_n[c, :p_c], plane_off[c, :p_c] = n, off
                pw = np.zeros(K, dtype=np.float64)
                pw[:k] = pw_all[m_cpu.numpy()]
                bases.append(sum(r.shape[0] for r in pmf_rows))
                # Row `code`: the faces whose plane faces the point (bit j: plane j does).
                codes = np.arange(1 << p_c)[:, None]
                facing = np.zeros((codes.shape[0], K), dtype=bool)
                facing[:, :k] = (codes >> tri_plane.numpy()[None, :]) & 1 == 1
                w = np.where(facing, pw, 0.0)
                total = w.sum(1, keepdims=True)
                w = np.where(total > 0, w, pw)  # inside the solid: every face is seen from behind
                prob, col, w = _alias_rows(w / w.sum(1, keepdims=True))
                pmf_rows.append(w)
                prob_rows.append(prob)
                col_rows.append(col)
                self.prim_slot[m] = c
                self.prim_col[m] = torch.arange(k, device=device)
            self.cull_prim = self.cull_prim.to(device)
            self.plane_n, self.plane_off = plane_n.to(device, dtype), plane_off.to(device, dtype)
            self.code_base = torch.tensor(bases, dtype=torch.int64, device=device)
            self.face_pmf = torch.from_numpy(np.concatenate(pmf_rows)).to(device, dtype)
            self.alias_prob = torch.from_numpy(np.concatenate(prob_rows)).to(device, dtype)
            self.alias_col = torch.from_numpy(np.concatenate(col_rows)).to(device)
        keys, inverse = torch.unique(group_of, return_inverse=True)
        gp = torch.zeros(keys.numel(), device=device, dtype=dtype).index_add_(0, inverse, self.pmf[prims])
        self.group_prim = keys  # (G,) the group's first prim
        self.group_pmf = gp     # (G,) selection probability (env share already taken out)
        self.prim_group_pmf = torch.zeros(n_prims, device=device, dtype=dtype)
        self.prim_group_pmf[prims] = gp[inverse]

    def _face_row(self, p: torch.Tensor, slot: torch.Tensor) -> torch.Tensor:
        """Table row (N,) of culled group ``slot`` (N,) for points p (N, 3): which planes face p."""
        C, P = self.plane_off.shape
        n, off = self.plane_n, self.plane_off  # (C, P, 3), (C, P)
        if C > 1:
            n, off = n.index_select(0, slot), off.index_select(0, slot)  # (N, P, 3), (N, P)
        # The signed distance to every plane at once, (N, P), its terms added in the order
        # the fused kernels add them (a matmul would be a cuBLAS call, and round otherwise);
        # then the facing bits summed into the code: a dozen kernels whatever P is.
        px, py, pz = p[:, 0:1], p[:, 1:2], p[:, 2:3]
        dist = px * n[..., 0] + py * n[..., 1] + pz * n[..., 2] - off
        code = ((dist > 0).long() << torch.arange(P, device=p.device)).sum(1)
        return rows(self.code_base, slot) + code

    def env_pdf(self, direction: torch.Tensor) -> torch.Tensor:
        """Solid-angle density (N,) of sampling the environment along ``direction``."""
        if self.env is None:
            return torch.zeros_like(direction[:, 0])
        return self.p_env * self.env.pdf(direction)

    # ------------------------------------------------------------------------------------------
    def sample(self, p: torch.Tensor, u: torch.Tensor) -> LightSample:
        """Sample a light point for shading points ``p`` (N, 3) with randoms ``u`` (N, 3)."""
        if self.env is None:
            return self._sample_area(p, u)
        d_env, pdf_env = self.env.sample(u[:, 1:3])
        le = self.env.eval(d_env)
        inf = torch.full_like(pdf_env, float("inf"))
        env = LightSample(direction=d_env, distance=inf, radiance=le, pdf=pdf_env * self.p_env,
                          prim=torch.full_like(p[:, 0], -1, dtype=torch.int64))
        if self.num_area_lights == 0:
            return env
        pick_env = u[:, 0] < self.p_env
        u_area = torch.cat([((u[:, :1] - self.p_env) / (1 - self.p_env)).clamp(0, 1 - 2**-24), u[:, 1:]], 1)
        area = self._sample_area(p, u_area)
        w = pick_env[:, None]
        return LightSample(direction=torch.where(w, env.direction, area.direction),
                           distance=torch.where(pick_env, env.distance, area.distance),
                           radiance=torch.where(w, env.radiance, area.radiance),
                           pdf=torch.where(pick_env, env.pdf, area.pdf),
                           prim=torch.where(pick_env, env.prim, area.prim))

    def _sample_area(self, p: torch.Tensor, u: torch.Tensor) -> LightSample:
        n = p.shape[0]
        G = self.group_pmf.shape[0]
        if G == 1:  # one light (group): nothing to choose at the top level, and no gathers
            g = self.group_prim.new_zeros(()).expand(n)
            v = u[:, 0]
            prim = self.group_prim.expand(n)
            pmf = self.pmf[self.group_prim].expand(n)
        else:
            x = (u[:, 0] * self.cdf[-1]).contiguous()
            g = torch.searchsorted(self.cdf, x, right=True).clamp(max=G - 1)
            if self.culled_groups:
                # Reuse u0 within the chosen group's stretch of the CDF for the face choice.
                lo = torch.where(g > 0, self.cdf[(g - 1).clamp_min(0)], 0.0)
                v = ((x - lo) / rows(self.group_pmf, g).clamp_min(1e-30)).clamp(0, 1 - 2**-24)
            prim = rows(self.group_prim, g)
            pmf = rows(self.pmf, prim)
        if self.culled_groups:
            slot = rows(self.prim_slot, prim)
            culled = slot >= 0
            slot = slot.clamp_min(0)
            row = self._face_row(p, slot)
            K = self.cull_prim.shape[1]
            xk = v * K
            col = xk.long().clamp(max=K - 1)
            at = row * K + col
            keep = (xk - col) < rows(self.alias_prob.reshape(-1), at)
            col = torch.where(keep, col, rows(self.alias_col.reshape(-1), at))
            face = rows(self.cull_prim.reshape(-1), slot * K + col)
            p_face = rows(self.face_pmf.reshape(-1), row * K + col)
            prim = torch.where(culled, face, prim)
            pmf = torch.where(culled, rows(self.group_pmf, g) * p_face, pmf)
        if not self.sphere_lights:
            direction, distance, pdf, radiance = self._sample_tri(p, prim, u)
        elif not self.tri_lights:
            direction, distance, pdf, radiance = self._sample_sph(p, prim, u)
        else:  # both kinds: each sampler on every row (clamped ids), the right one kept
            tri = prim < self.num_triangles
            d_t, dist_t, pdf_t, le_t = self._sample_tri(p, prim.clamp(max=self.num_triangles - 1), u)
            d_s, dist_s, pdf_s, le_s = self._sample_sph(p, prim.clamp(min=self.num_triangles), u)
            w = tri[:, None]
            direction, distance = torch.where(w, d_t, d_s), torch.where(tri, dist_t, dist_s)
            pdf, radiance = torch.where(tri, pdf_t, pdf_s), torch.where(w, le_t, le_s)
        pdf = pdf * pmf
        ok = torch.isfinite(pdf) & (pdf > 0) & (distance > 0)
        return LightSample(direction=direction, distance=torch.where(ok, distance, 0.0),
                           radiance=torch.where(ok[:, None], radiance, 0.0),
                           pdf=torch.where(ok, pdf, 0.0), prim=prim)

    def pdf(self, origin: torch.Tensor, direction: torch.Tensor, t: torch.Tensor, prim: torch.Tensor,
            hit_pos: torch.Tensor, hit_normal: torch.Tensor) -> torch.Tensor:
        """Solid-angle density with which :meth:`sample` would pick the emitter point hit by
        the rays (origin, direction) at distance t on ``prim``. Shapes (N, ...).
        Instance triangles (ids past ``T + S``) are never emitters: density 0."""
        outside = prim >= self.pmf.shape[0]
        prim = torch.where(outside, -1, prim)
        pmf = rows(self.pmf, prim.clamp_min(0))
        if self.culled_groups:
            pc = prim.clamp_min(0)
            slot = rows(self.prim_slot, pc)
            culled = slot >= 0
            row = self._face_row(origin, slot.clamp_min(0))
            col = rows(self.prim_col, pc).clamp_min(0)
            p_face = rows(self.face_pmf.reshape(-1), row * self.cull_prim.shape[1] + col)
            pmf = torch.where(culled, rows(self.prim_group_pmf, pc) * p_face, pmf)
        cos_l = dot(direction, hit_normal).abs()
        if self.tri_lights:
            # Without sphere lights a (non-emitting) sphere's row may read a triangle's
            # area: its pmf is 0, so no mask is needed.
            area_pdf = rows(self.inv_area, prim.clamp(0, self.num_triangles - 1))
            if self.sphere_lights:
                area_pdf = torch.where(prim < self.num_triangles, area_pdf, 0.0)
            result = pmf * area_pdf * t * t / cos_l.clamp_min(1e-12)
        else:
            result = torch.zeros_like(t)
        if self.sphere_lights:
            s = (prim - self.num_triangles).clamp_min(0)
            is_s = prim >= self.num_triangles
            cap, inside_or_ellipsoid = self._cap_pdf(origin, s)
            area_w = self._sphere_area_pdf(hit_pos, s) * t * t / cos_l.clamp_min(1e-12)
            sph_pdf = torch.where(inside_or_ellipsoid, area_w, cap)
            result = torch.where(is_s, pmf * sph_pdf, result)
        return torch.where((cos_l > 0) & ~outside, result, 0.0)

    # ------------------------------------------------------------------------------------------
    def _sample_tri(self, p, tri, u):
        su = u[:, 1].sqrt()
        b1 = (su * (1 - u[:, 2]))[:, None]
        b2 = (su * u[:, 2])[:, None]
        # One gather of the light triangles' packed geometry instead of five.
        g = rows(self.tri_pack, rows(self.light_local, tri))
        v0, e1, e2, ng, area = g[:, 0:3], g[:, 3:6], g[:, 6:9], g[:, 9:12], g[:, 12]
        q = v0 + b1 * e1 + b2 * e2
        d = q - p
        dist = d.norm(dim=-1)
        d = d / dist.clamp_min(1e-30)[:, None]
        cos_l = dot(d, ng).abs()
        # Grazing rows divide by 1 and are then zeroed: a division by a clamped 1e-30
        # would overflow its derivative, and 0 × inf in the backward is NaN.
        seen = cos_l > 1e-7
        pdf = dist * dist / (area.clamp_min(1e-30) * torch.where(seen, cos_l, 1.0))
        pdf = torch.where(seen, pdf, 0.0)
        m = rows(self.tri_mat, tri)
        le = rows(self.emission, m)
        if self.tex_emission is not None:
            tid = rows(self.tex_emission, m)
            uvs = self.tri_uv[tri] if self.tri_uv is not None else None
            if uvs is None:
                uv = torch.cat([b1, b2], -1)
            else:
                uv = (1 - b1 - b2) * uvs[:, 0] + b1 * uvs[:, 1] + b2 * uvs[:, 2]
            le = le * self.textures.lookup(tid, uv, masked=self.masked_lookups)
        return d, dist, pdf, le

    def _cap_pdf(self, p, s):
        """Cone pdf from p towards sphere s, and where the cone sampler does not apply."""
        c, r = rows(self.s_c, s), rows(self.s_radius, s)
        cp = c - p
        D2 = dot(cp, cp)
        sin2 = (r * r / D2.clamp_min(1e-30)).clamp(max=1.0)
        cos_max = sqrt_clamped(1 - sin2)
        one_minus = sin2 / (1 + cos_max)  # 1 - cos_max without cancellation
        pdf = 1.0 / (2 * math.pi * one_minus.clamp_min(1e-30))
        fallback = (~rows(self.s_uniform, s)) | (D2 <= r * r * (1 + 1e-4))
        return pdf, fallback

    def _sphere_area_pdf(self, q, s):
        """Area density at world point q on ellipsoid s for uniform object-space sampling."""
        po = matvec(rows(self.s_Ainv, s), q - rows(self.s_c, s))
        n_obj = po / po.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        # dA_world = |det A| |A^{-T} n| dA_obj; object sphere area = pi (radius 0.5).
        scale = rows(self.s_det, s) * matvec_transposed(rows(self.s_Ainv, s), n_obj).norm(dim=-1)
        return 1.0 / (math.pi * scale.clamp_min(1e-30))

    def _sample_sph(self, p, prim, u):
        s = prim - self.num_triangles
        c, r = rows(self.s_c, s), rows(self.s_radius, s)
        pdf_cap, fallback = self._cap_pdf(p, s)
        # Cone sampling towards the centre.
        to_c = c - p
        D = to_c.norm(dim=-1)
        w = to_c / D.clamp_min(1e-30)[:, None]
        sin2max = (r * r / (D * D).clamp_min(1e-30)).clamp(max=1.0)
        cos_max = sqrt_clamped(1 - sin2max)
        one_minus = sin2max / (1 + cos_max)
        cos_t = 1 - u[:, 1] * one_minus
        sin2_t = (1 - cos_t * cos_t).clamp_min(0)
        phi = 2 * math.pi * u[:, 2]
        tx, ty = orthonormal_basis(w)
        sin_t = sqrt_clamped(sin2_t)
        d_cap = (sin_t * torch.cos(phi))[:, None] * tx + (sin_t * torch.sin(phi))[:, None] * ty + cos_t[:, None] * w
        dist_cap = D * cos_t - sqrt_clamped(r * r - D * D * sin2_t)
        # Object-space area sampling (ellipsoids, or p inside the sphere).
        z = 1 - 2 * u[:, 1]
        rr = (1 - z * z).clamp_min(0).sqrt()
        po = 0.5 * torch.stack([rr * torch.cos(phi), rr * torch.sin(phi), z], -1)
        q = matvec(rows(self.s_W, s), po) + c
        dq = q - p
        dist_a = dq.norm(dim=-1)
        d_a = dq / dist_a.clamp_min(1e-30)[:, None]
        n_w = matvec_transposed(rows(self.s_Ainv, s), po)
        n_w = n_w / n_w.norm(dim=-1, keepdim=True).clamp_min(1e-30)
        cos_l = dot(d_a, n_w).abs()
        seen = cos_l > 1e-7  # grazing rows divide by 1, as in _sample_tri
        pdf_a = self._sphere_area_pdf(q, s) * dist_a * dist_a / torch.where(seen, cos_l, 1.0)
        pdf_a = torch.where(seen, pdf_a, 0.0)
        fb = fallback[:, None]
        d = torch.where(fb, d_a, d_cap)
        dist = torch.where(fallback, dist_a, dist_cap)
        pdf = torch.where(fallback, pdf_a, pdf_cap)
        le = self.emission[self.sph_mat[s]]
        if self.tex_emission is not None:  # lat-long uv of the sampled point, as in geometry.surface
            q = p + d * dist[:, None]
            po = matvec(self.s_Ainv[s], q - c)
            po = po * (0.5 / po.norm(dim=-1, keepdim=True).clamp_min(1e-30))
            uv = torch.stack([0.5 + torch.atan2(po[:, 0], po[:, 2]) / (2 * math.pi),
                              0.5 + torch.asin((2 * po[:, 1]).clamp(-1, 1)) / math.pi], -1)
            le = le * self.textures.lookup(self.tex_emission[self.sph_mat[s]], uv, masked=self.masked_lookups)
        return d, dist, pdf, le
