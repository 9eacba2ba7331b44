"""Triton BVH traversal: one kernel, one program lane per ray, a per-ray stack.

The tree is the one :func:`torchpt.geometry.bvh.build_bvh` makes; traversal mirrors
:meth:`torchpt.geometry.bvh.TriangleBVH.query` step for step (test both children of the
current node, descend into the nearer one hit and push the farther one, or test a leaf's
triangles with Möller–Trumbore; pop, skipping entries pruned by the best t), so the two
visit nodes in the same order and agree on hits, up to float rounding on t.
The stack lives in a global scratch buffer (N, depth) of int32 node ids plus float32
t_near: each lane indexes its own row, which the GPU keeps in L1 like local memory.

Float32 only. ``watertight=True`` is not implemented here; the intersector then
falls back to the torch traversal (see ``TritonBVHIntersector``).
"""

from __future__ import annotations

import torch

try:  # Triton is optional: CUDA fast path, or the CPU interpreter under TRITON_INTERPRET=1.
    import triton
    import triton.language as tl
except Exception:  # pragma: no cover - absence is a supported configuration
    triton = None
    tl = None


def available() -> bool:
    return triton is not None


if triton is not None:

    @triton.jit
    def _slab(ox, oy, oz, ix, iy, iz, n_ptr, node, m):
        """t_near, hit of the ray against box ``node`` (layout (Nn, 6): min xyz, max xyz)."""
        x0 = (tl.load(n_ptr + node * 6 + 0, mask=m, other=0.0) - ox) * ix
        x1 = (tl.load(n_ptr + node * 6 + 3, mask=m, other=0.0) - ox) * ix
        y0 = (tl.load(n_ptr + node * 6 + 1, mask=m, other=0.0) - oy) * iy
        y1 = (tl.load(n_ptr + node * 6 + 4, mask=m, other=0.0) - oy) * iy
        z0 = (tl.load(n_ptr + node * 6 + 2, mask=m, other=0.0) - oz) * iz
        z1 = (tl.load(n_ptr + node * 6 + 5, mask=m, other=0.0) - oz) * iz
        # 0 * inf (origin on a slab plane of a parallel ray) is NaN: inside that slab.
        # (3e38 stands in for infinity: a plain float literal compiles everywhere.)
        nx = (x0 != x0) | (x1 != x1)
        ny = (y0 != y0) | (y1 != y1)
        nz = (z0 != z0) | (z1 != z1)
        lo = tl.maximum(tl.maximum(tl.where(nx, -3.0e38, tl.minimum(x0, x1)), tl.where(ny, -3.0e38, tl.minimum(y0, y1))),
                        tl.where(nz, -3.0e38, tl.minimum(z0, z1)))
        hi = tl.minimum(tl.minimum(tl.where(nx, 3.0e38, tl.maximum(x0, x1)), tl.where(ny, 3.0e38, tl.maximum(y0, y1))),
                        tl.where(nz, 3.0e38, tl.maximum(z0, z1)))
        lo = tl.maximum(lo, 0.0)
        hi = hi * 1.0000007152557373  # 1 + 2 gamma(3) in float32 (Ize 2013), as kernels.ray_aabb
        return lo, m & (lo <= hi)

    @triton.jit
    def _bvh_kernel(o_ptr, d_ptr, tmax_ptr, n_ptr, left_ptr, lstart_ptr, lcount_ptr, v_ptr,
                    stk_ptr, stkt_ptr, out_t_ptr, out_j_ptr, out_b_ptr, N,
                    D: tl.constexpr, MAX_LEAF: tl.constexpr, ANY_HIT: tl.constexpr, BLOCK: tl.constexpr):
        ray = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        live = ray < N
        ox = tl.load(o_ptr + ray * 3 + 0, mask=live, other=0.0)
        oy = tl.load(o_ptr + ray * 3 + 1, mask=live, other=0.0)
        oz = tl.load(o_ptr + ray * 3 + 2, mask=live, other=0.0)
        dx = tl.load(d_ptr + ray * 3 + 0, mask=live, other=1.0)
        dy = tl.load(d_ptr + ray * 3 + 1, mask=live, other=1.0)
        dz = tl.load(d_ptr + ray * 3 + 2, mask=live, other=1.0)
        ix, iy, iz = 1.0 / dx, 1.0 / dy, 1.0 / dz
        best_t = tl.load(tmax_ptr + ray, mask=live, other=0.0)
        best_j = tl.full((BLOCK,), -1, tl.int32)
        best_u = tl.zeros((BLOCK,), tl.float32)
        best_v = tl.zeros((BLOCK,), tl.float32)
        row = ray.to(tl.int64) * D
        tn, h = _slab(ox, oy, oz, ix, iy, iz, n_ptr, tl.zeros((BLOCK,), tl.int32), live)
        h = h & (tn < best_t)
        # Each lane has a current node; it descends into the nearer child hit and pushes the
        # farther one only when both are hit (as the torch traversal does).
        cur = tl.zeros((BLOCK,), tl.int32)
        alive = h
        sp = tl.zeros((BLOCK,), tl.int32)
        while tl.max(alive.to(tl.int32), axis=0) > 0:
            node = cur
            lft = tl.load(left_ptr + node, mask=alive, other=-1)
            leaf = alive & (lft < 0)
            inner = alive & (lft >= 0)
            # -- leaf: Möller–Trumbore against each of its triangles ---------------------------
            start = tl.load(lstart_ptr + node, mask=leaf, other=0)
            cnt = tl.load(lcount_ptr + node, mask=leaf, other=0)
            for k in tl.static_range(MAX_LEAF):
                mk = leaf & (k < cnt)
                j = start + k
                vb = v_ptr + j.to(tl.int64) * 9
                ax = tl.load(vb + 0, mask=mk, other=0.0)
                ay = tl.load(vb + 1, mask=mk, other=0.0)
                az = tl.load(vb + 2, mask=mk, other=0.0)
                e1x = tl.load(vb + 3, mask=mk, other=0.0) - ax
                e1y = tl.load(vb + 4, mask=mk, other=0.0) - ay
                e1z = tl.load(vb + 5, mask=mk, other=0.0) - az
                e2x = tl.load(vb + 6, mask=mk, other=0.0) - ax
                e2y = tl.load(vb + 7, mask=mk, other=0.0) - ay
                e2z = tl.load(vb + 8, mask=mk, other=0.0) - az
                px = dy * e2z - dz * e2y
                py = dz * e2x - dx * e2z
                pz = dx * e2y - dy * e2x
                det = e1x * px + e1y * py + e1z * pz
                n1 = tl.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
                n2 = tl.sqrt(e2x * e2x + e2y * e2y + e2z * e2z)
                par = tl.abs(det) <= 1e-12 * (n1 * n2)
                inv = 1.0 / tl.where(par, 1.0, det)
                sx, sy, sz = ox - ax, oy - ay, oz - az
                b1 = (sx * px + sy * py + sz * pz) * inv
                qx = sy * e1z - sz * e1y
                qy = sz * e1x - sx * e1z
                qz = sx * e1y - sy * e1x
                b2 = (dx * qx + dy * qy + dz * qz) * inv
                t = (e2x * qx + e2y * qy + e2z * qz) * inv
                ok = mk & (~par) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0) & (t < best_t)
                best_t = tl.where(ok, t, best_t)
                best_j = tl.where(ok, j, best_j)
                best_u = tl.where(ok, b1, best_u)
                best_v = tl.where(ok, b2, best_v)
            # -- inner: both children; go to the near one, push the far one -----------------
            c0 = tl.where(inner, lft, 0)
            t0, h0 = _slab(ox, oy, oz, ix, iy, iz, n_ptr, c0, inner)
            t1, h1 = _slab(ox, oy, oz, ix, iy, iz, n_ptr, c0 + 1, inner)
            h0 = h0 & (t0 < best_t)
            h1 = h1 & (t1 < best_t)
            both = h0 & h1
            go = h0 | h1
            first = tl.where(both, (t1 < t0).to(tl.int32), (~h0).to(tl.int32))
            cur = tl.where(go, c0 + first, cur)
            tl.store(stk_ptr + row + sp, c0 + 1 - first, mask=both)
            tl.store(stkt_ptr + row + sp, tl.where(first == 1, t0, t1), mask=both)
            sp = sp + both.to(tl.int32)
            # -- pop after a leaf or a miss of both children, skipping pruned entries --------
            need = leaf | (inner & ~go)
            if ANY_HIT:
                alive = alive & (best_j < 0)
                need = need & alive
            while tl.max(need.to(tl.int32), axis=0) > 0:
                can = need & (sp > 0)
                alive = alive & ~(need & (sp == 0))  # empty stack: done
                sp = sp - can.to(tl.int32)
                e = tl.load(stk_ptr + row + sp, mask=can, other=0)
                te = tl.load(stkt_ptr + row + sp, mask=can, other=3.0e38)
                ok = can & (te < best_t)
                cur = tl.where(ok, e, cur)
                need = can & ~ok
        tl.store(out_t_ptr + ray, best_t, mask=live)
        tl.store(out_j_ptr + ray, best_j, mask=live)
        tl.store(out_b_ptr + ray * 2 + 0, best_u, mask=live)
        tl.store(out_b_ptr + ray * 2 + 1, best_v, mask=live)


class TritonTriangles:
    """Packed float32 copies of a :class:`~torchpt.geometry.bvh.BVH` for the kernel."""

    def __init__(self, vertices: torch.Tensor, bvh) -> None:
        if triton is None:
            raise RuntimeError("triton is not importable")
        self.bvh = bvh
        f32 = torch.float32
        self.nodes = torch.cat([bvh.node_min, bvh.node_max], 1).to(f32).contiguous()  # (Nn, 6)
        self.left = bvh.left.to(torch.int32).contiguous()
        self.lstart = bvh.leaf_start.to(torch.int32).contiguous()
        self.lcount = bvh.leaf_count.to(torch.int32).contiguous()
        from torchpt.geometry.kernels import degenerate_triangles
        v = vertices[bvh.prim_index]
        # Degenerate triangles get NaN corners: every comparison in the hit test is then
        # false, so they are never hit (the torch traversal masks them out instead).
        v = torch.where(degenerate_triangles(v)[:, None, None], float("nan"), v)
        self.v = v.to(f32).reshape(-1, 9).contiguous()  # leaf order
        self.prim_index = bvh.prim_index
        self.D = bvh.depth + 2

    def query(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor | None = None, any_hit: bool = False,
              block: int = 128, num_warps: int = 4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Same contract as :meth:`torchpt.geometry.bvh.TriangleBVH.query`."""
        out_t, out_j, out_b = self._launch(o, d, t_max, any_hit, block, num_warps)
        j = out_j.long()
        hit = j >= 0
        tri = torch.where(hit, self.prim_index[j.clamp_min(0)], -1)
        t = torch.where(hit, out_t, float("inf")).to(o.dtype)
        return t, tri, out_b.to(o.dtype)

    def occluded(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """(N,) bool: some triangle lies within (0, t_max) of the ray. The any-hit kernel
        alone, without the id gather and conversions that :meth:`query` finishes with
        (shadow rays need only this mask)."""
        return self._launch(o, d, t_max, True)[1] >= 0

    def _launch(self, o, d, t_max, any_hit: bool, block: int = 128, num_warps: int = 4):
        """The kernel: leaf-order (t (N,) float32, triangle (N,) int32 or -1, bary (N, 2))."""
        N = o.shape[0]
        dev = o.device
        o32 = o.to(torch.float32).contiguous()
        d32 = d.to(torch.float32).contiguous()
        tm = (torch.full((N,), float("inf"), device=dev) if t_max is None else t_max.to(torch.float32)).contiguous()
        out_t = torch.empty(N, device=dev, dtype=torch.float32)
        out_j = torch.empty(N, device=dev, dtype=torch.int32)
        out_b = torch.empty(N, 2, device=dev, dtype=torch.float32)
        if N:
            stk = torch.empty(N * self.D, device=dev, dtype=torch.int32)
            stkt = torch.empty(N * self.D, device=dev, dtype=torch.float32)
            grid = (triton.cdiv(N, block),)
            _bvh_kernel[grid](o32, d32, tm, self.nodes, self.left, self.lstart, self.lcount, self.v,
                              stk, stkt, out_t, out_j, out_b, N, D=self.D, MAX_LEAF=self.bvh.max_leaf,
                              ANY_HIT=bool(any_hit), BLOCK=block, num_warps=num_warps)
        return out_t, out_j, out_b


class TritonBVHIntersector:
    """The torch :class:`~torchpt.geometry.bvh.BVHIntersector` with its traversal in Triton.

    Built on the torch intersector (same tree, same sphere handling); ``watertight``
    keeps the torch traversal, which has the watertight test.
    """

    def __init__(self, scene, watertight: bool = False, **kw) -> None:
        from torchpt.geometry.bvh import BVHIntersector
        kw.setdefault("chunk", 1 << 22)  # the kernel needs no chunking; this only bounds the stack buffer
        self.base = BVHIntersector(scene, watertight=watertight, **kw)
        self.num_triangles = self.base.num_triangles
        self.kernel = None
        if self.base.tris is not None and not watertight:
            self.kernel = TritonTriangles(scene.triangles.vertices, self.base.bvh)
            self.base.tris_torch = self.base.tris
            self.base.tris = self.kernel  # same query() contract

    def closest_hit(self, origin, direction):
        return self.base.closest_hit(origin, direction)

    def any_hit(self, origin, direction, t_max):
        return self.base.any_hit(origin, direction, t_max)
