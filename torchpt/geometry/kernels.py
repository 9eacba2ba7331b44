"""Batched intersection kernels: ray-triangle, ray-sphere, ray-AABB.

All kernels broadcast over leading dimensions, return ``inf`` for misses and never
NaN, including for rays parallel to faces or slabs and rays along coordinate axes.
"""

from __future__ import annotations

import torch

from torchpt.vector import dot


def _cross(ax, ay, az, bx, by, bz):
    """a x b from components. ``addcmul`` fuses the multiply-add (one rounding), which is
    how ``torch.linalg.cross`` rounds on the CPU: the same bits, a little more accurate
    than a separate product and difference."""
    return (torch.addcmul(-(az * by), ay, bz), torch.addcmul(-(ax * bz), az, bx),
            torch.addcmul(-(ay * bx), ax, by))


def ray_triangle(o: torch.Tensor, d: torch.Tensor, v0: torch.Tensor, e1: torch.Tensor, e2: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Möller–Trumbore. o, d (..., 3); triangle v0 and edges e1 = v1 - v0, e2 = v2 - v0 (..., 3).

    Returns (t, b1, b2) of shape (...): t = inf where the ray misses (or t <= 0), and
    barycentrics of v1 and v2. Two-sided.

    Written per component (cross and dot products spelled out), so every op is one
    elementwise pass over the broadcast shape: ~1.5x faster than ``linalg.cross`` and
    ``sum(-1)`` over a trailing dimension of 3. The products round as those did (see
    :func:`_cross`; dots sum x, y, z in order), so the results are the same.
    """
    ox, oy, oz = o.unbind(-1)
    dx, dy, dz = d.unbind(-1)
    ax, ay, az = e1.unbind(-1)
    bx, by, bz = e2.unbind(-1)
    px, py, pz = _cross(dx, dy, dz, bx, by, bz)  # p = d x e2
    det = ax * px + ay * py + az * pz
    # A scale-free parallel test: det relative to |e1||e2| (|d| = 1).
    norms = (ax * ax + ay * ay + az * az).sqrt() * (bx * bx + by * by + bz * bz).sqrt()
    parallel = det.abs() <= 1e-12 * norms
    inv_det = 1.0 / torch.where(parallel, 1.0, det)
    vx, vy, vz = v0.unbind(-1)
    sx, sy, sz = ox - vx, oy - vy, oz - vz  # s = o - v0
    b1 = (sx * px + sy * py + sz * pz) * inv_det
    qx, qy, qz = _cross(sx, sy, sz, ax, ay, az)  # q = s x e1
    b2 = (dx * qx + dy * qy + dz * qz) * inv_det
    t = (bx * qx + by * qy + bz * qz) * inv_det
    ok = (~parallel) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0)
    return torch.where(ok, t, float("inf")), torch.where(ok, b1, 0.0), torch.where(ok, b2, 0.0)


def ray_triangle_rows(o: torch.Tensor, d: torch.Tensor, tri_rows: torch.Tensor, j: torch.Tensor, watertight: bool
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rays o, d (..., 3) against the triangles ``j`` (...) of ``tri_rows`` (T, 9): their
    corners (``watertight``: :func:`ray_triangle_watertight`) or v0, e1, e2
    (:func:`ray_triangle`), one row each. Returns (t, b1, b2) of shape (...)."""
    r = tri_rows.index_select(0, j.reshape(-1)).view(*j.shape, 9)
    test = ray_triangle_watertight if watertight else ray_triangle
    return test(o, d, r[..., 0:3], r[..., 3:6], r[..., 6:9])


def ray_unit_sphere(o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Nearest t > 0 where o + t d meets the sphere |x| = 0.5 (object space), else inf.

    ``d`` need not be unit length (it is the world direction mapped to object space,
    so t is the world distance). Uses the stable form of Ray Tracing Gems ch. 7:
    the discriminant from the ray's closest approach, and the root that avoids
    cancellation. Rays starting inside return the exit distance.
    """
    a = dot(d, d)
    b = dot(o, d)  # half of the usual b
    a_safe = torch.where(a > 0, a, 1.0)
    closest = o - (b / a_safe)[..., None] * d
    disc = a * (0.25 - dot(closest, closest))
    hit = (disc >= 0) & (a > 0)
    sq = torch.sqrt(disc.clamp_min(0.0))
    c = dot(o, o) - 0.25
    qq = -(b + torch.where(b >= 0, sq, -sq))
    q_safe = torch.where(qq == 0, 1.0, qq)
    t0 = c / q_safe
    t1 = qq / a_safe
    lo = torch.minimum(t0, t1)
    hi = torch.maximum(t0, t1)
    inf = torch.full_like(lo, float("inf"))
    t = torch.where(lo > 0, lo, torch.where(hi > 0, hi, inf))
    return torch.where(hit, t, inf)


def ray_aabb(o: torch.Tensor, inv_d: torch.Tensor, bmin: torch.Tensor, bmax: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test. o, inv_d = 1/d (..., 3); boxes bmin, bmax (..., 3).

    Returns (t_near, t_far, hit). A zero direction component gives inf in ``inv_d``;
    0 * inf (origin on a slab plane) would be NaN, so it is read as "inside that
    slab". ``t_far`` is scaled by 1 + 2*gamma(3) (Ize 2013) so rounding never culls
    a true hit.
    """
    t1 = (bmin - o) * inv_d
    t2 = (bmax - o) * inv_d
    on_plane = torch.isnan(t1) | torch.isnan(t2)  # parallel ray lying on a slab plane: inside it
    lo = torch.where(on_plane, -float("inf"), torch.minimum(t1, t2))
    hi = torch.where(on_plane, float("inf"), torch.maximum(t1, t2))
    t_near = lo.amax(-1).clamp_min(0.0)
    t_far = hi.amin(-1) * (1.0 + 2.0 * 3.0 * torch.finfo(o.dtype).eps)
    return t_near, t_far, t_near <= t_far


def ray_triangle_watertight(o: torch.Tensor, d: torch.Tensor, p0: torch.Tensor, p1: torch.Tensor,
                            p2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Watertight ray-triangle test (Woop, Benthin, Wald 2013; pbrt-v4 ``IntersectTriangle``).

    o, d (..., 3); corners p0, p1, p2 (..., 3), broadcasting. Returns (t, b1, b2) like
    :func:`ray_triangle`. The ray is moved to the origin and sheared so it points along
    +z; the hit test is then three 2D edge functions. A shared edge gets exactly
    negated edge functions in its two triangles (same products, swapped operands), so a
    ray never slips between them. Edge functions that round to 0 in float32 are redone in
    float64, as pbrt does, so edge and vertex hits are decided consistently.
    """
    shape = torch.broadcast_shapes(o.shape, d.shape, p0.shape, p1.shape, p2.shape)
    # Axis order: z = the dominant direction axis; x, y swapped when d_z < 0 to keep winding.
    kz = d.abs().argmax(-1)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    dz_signed = d.gather(-1, kz[..., None]).squeeze(-1)
    neg = dz_signed < 0
    kx, ky = torch.where(neg, ky, kx), torch.where(neg, kx, ky)
    idx = torch.stack([kx, ky, kz], -1).expand(shape)
    dp = d.expand(shape).gather(-1, idx)
    sx, sy, sz = -dp[..., 0] / dp[..., 2], -dp[..., 1] / dp[..., 2], 1.0 / dp[..., 2]

    def local(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q = (p - o).expand(shape).gather(-1, idx)
        return q[..., 0] + sx * q[..., 2], q[..., 1] + sy * q[..., 2], q[..., 2]

    (x0, y0, z0), (x1, y1, z1), (x2, y2, z2) = local(p0), local(p1), local(p2)

    def edges(x0, y0, x1, y1, x2, y2):
        return x1 * y2 - y1 * x2, x2 * y0 - y2 * x0, x0 * y1 - y0 * x1

    w0, w1, w2 = edges(x0, y0, x1, y1, x2, y2)
    if o.dtype != torch.float64:
        zero = (w0 == 0) | (w1 == 0) | (w2 == 0)
        if bool(zero.any()):
            dd = [a.double() for a in (x0, y0, x1, y1, x2, y2)]
            w0, w1, w2 = (torch.where(zero, wd.to(w.dtype), w) for w, wd in zip((w0, w1, w2), edges(*dd)))
    inside = ~(((w0 < 0) | (w1 < 0) | (w2 < 0)) & ((w0 > 0) | (w1 > 0) | (w2 > 0)))
    det = w0 + w1 + w2
    t_scaled = (w0 * z0 + w1 * z1 + w2 * z2) * sz
    ok = inside & (det != 0) & (t_scaled * torch.sign(det) > 0) & torch.isfinite(sz)
    det_safe = torch.where(det != 0, det, 1.0)
    inf = torch.full_like(det, float("inf"))
    t = torch.where(ok, t_scaled / det_safe, inf)
    return t, torch.where(ok, w1 / det_safe, 0.0), torch.where(ok, w2 / det_safe, 0.0)


def degenerate_triangles(v: torch.Tensor, sin_tol: float = 1e-6) -> torch.Tensor:
    """(T,) bool: triangles ``v`` (T, 3, 3) with (near-)collinear or coincident corners.

    |e1 x e2| <= sin_tol |e1| |e2| (in float64): the corners are collinear to within
    what float32 can resolve. The accelerators never report hits on these, so a
    zero-area triangle that bypassed ``SceneBuilder``'s filter stays invisible in every
    backend alike.
    """
    v = v.double()
    e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    return torch.linalg.cross(e1, e2).norm(dim=-1) <= sin_tol * e1.norm(dim=-1) * e2.norm(dim=-1)
