"""Triton BVH traversal: one kernel, one program lane per ray, a per-ray stack.

One compiled kernel (:func:`trace_kernel`) serves closest hits, any hits and the fused
shadow rays, its mode a runtime argument, and it is compiled in a background thread as
the tracer is built (:func:`precompile`): a compile costs seconds of CPU, which the first
render of a process would otherwise wait for (docs/accel.md, "Compile time").

The tree is the one :func:`torchpt.geometry.bvh_build.build_bvh` makes. Per lane the
kernel tests both children of the current node, descends into the nearer one hit and
pushes the farther one, or tests a leaf's triangles with Möller–Trumbore; then pops,
skipping entries pruned by the best t. It finds the hits the torch traversal
(:class:`~torchpt.geometry.bvh.TriangleBVH`) finds, up to float32 rounding (FMA
contraction) on t and at exact ties.
The stack lives in a global scratch buffer (N, depth) of int32 node ids plus float32
t_near: each lane indexes its own row, which the GPU keeps in L1 like local memory.

Float32 only. ``watertight=True`` is not implemented here; the intersector then
falls back to the torch traversal (see ``TritonBVHIntersector``).
"""

from __future__ import annotations

from concurrent.futures import Future

import torch

from torchpt.geometry.bvh import BVHIntersector, TriangleBVH
from torchpt.geometry.bvh_build import BVH, build_bvh
from torchpt.geometry.kernels import degenerate_triangles
from torchpt.geometry.queries import add_unoccluded_by_mask
from torchpt.geometry.spheres import SphereSet
from torchpt.options import TracerOptions
from torchpt import triton_warmup

try:  # Triton is optional: CUDA fast path, or the CPU interpreter under TRITON_INTERPRET=1.
    import triton
    import triton.language as tl
except Exception:  # pragma: no cover - absence is a supported configuration
    triton = None
    tl = None


# What :func:`trace_kernel` does with its rays (its runtime ``mode``).
CLOSEST, ANY, SHADOW = 0, 1, 2
# Triangles per leaf of the trees built here (build_bvh's default): the kernel's one
# compile-time constant besides the block shape.
LEAF_SIZE = 4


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
    def _traverse(ox, oy, oz, dx, dy, dz, best_t, live, n_ptr, left_ptr, lstart_ptr, lcount_ptr, v_ptr,
                  stk_ptr, stkt_ptr, row, any_hit, BLOCK: tl.constexpr):
        """The lanes' rays through the tree from the root: (best_t, triangle j (leaf order,
        -1: none), b1, b2) of the nearest hit before ``best_t``, or where ``any_hit`` (a
        runtime int: one compiled kernel serves both) is not 0 of the first one found. ``row``:
        each lane's offset into the stack buffers."""
        ix, iy, iz = 1.0 / dx, 1.0 / dy, 1.0 / dz
        best_j = tl.full((BLOCK,), -1, tl.int32)
        best_u = tl.zeros((BLOCK,), tl.float32)
        best_v = tl.zeros((BLOCK,), tl.float32)
        tn, h = _slab(ox, oy, oz, ix, iy, iz, n_ptr, tl.zeros((BLOCK,), tl.int32), live)
        h = h & (tn < best_t)
        # Each lane has a current node; it descends into the nearer child hit and pushes the
        # farther one only when both are hit (as the torch traversal does).
        cur = tl.zeros((BLOCK,), tl.int32)
        alive = h
        sp = tl.zeros((BLOCK,), tl.int32)
        first_hit = tl.full((BLOCK,), any_hit, tl.int32) != 0
        while tl.max(alive.to(tl.int32), axis=0) > 0:
            node = cur
            lft = tl.load(left_ptr + node, mask=alive, other=-1)
            leaf = alive & (lft < 0)
            inner = alive & (lft >= 0)
            # -- leaf: Möller–Trumbore against each of its triangles ---------------------------
            start = tl.load(lstart_ptr + node, mask=leaf, other=0)
            cnt = tl.load(lcount_ptr + node, mask=leaf, other=0)
            # A loop, not unrolled: Triton's coalescing pass costs about (memory ops) x (ops
            # of the kernel), so four copies of the test's nine loads made the compile
            # ~2.3x longer (docs/accel.md, "Compile time"). It runs to the largest leaf
            # among the lanes: they step through the tree together, and at most steps no
            # lane is at a leaf. (So the leaf size is no constexpr either: one compile
            # serves every tree.)
            for k in range(tl.max(cnt, axis=0)):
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
            need = leaf | (inner & ~go)  # (within alive)
            alive = alive & ~(first_hit & (best_j >= 0))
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
        return best_t, best_j, best_u, best_v

    @triton.jit
    def _load_rays(o_ptr, d_ptr, ray, live):
        ox = tl.load(o_ptr + ray * 3 + 0, mask=live, other=0.0)
        oy = tl.load(o_ptr + ray * 3 + 1, mask=live, other=0.0)
        oz = tl.load(o_ptr + ray * 3 + 2, mask=live, other=0.0)
        dx = tl.load(d_ptr + ray * 3 + 0, mask=live, other=1.0)
        dy = tl.load(d_ptr + ray * 3 + 1, mask=live, other=1.0)
        dz = tl.load(d_ptr + ray * 3 + 2, mask=live, other=1.0)
        return ox, oy, oz, dx, dy, dz

    @triton.jit
    def _unit_sphere_t(ox, oy, oz, dx, dy, dz, s_ptr):
        """:func:`torchpt.geometry.kernels.ray_unit_sphere` of the world rays against the
        sphere whose object map (A row-major, then b: 12 floats) is at ``s_ptr``, in the
        torch version's order of operations."""
        a00, a01, a02 = tl.load(s_ptr + 0), tl.load(s_ptr + 1), tl.load(s_ptr + 2)
        a10, a11, a12 = tl.load(s_ptr + 3), tl.load(s_ptr + 4), tl.load(s_ptr + 5)
        a20, a21, a22 = tl.load(s_ptr + 6), tl.load(s_ptr + 7), tl.load(s_ptr + 8)
        px = a00 * ox + a01 * oy + a02 * oz + tl.load(s_ptr + 9)
        py = a10 * ox + a11 * oy + a12 * oz + tl.load(s_ptr + 10)
        pz = a20 * ox + a21 * oy + a22 * oz + tl.load(s_ptr + 11)
        qx = a00 * dx + a01 * dy + a02 * dz
        qy = a10 * dx + a11 * dy + a12 * dz
        qz = a20 * dx + a21 * dy + a22 * dz
        a = qx * qx + qy * qy + qz * qz
        b = px * qx + py * qy + pz * qz
        a_safe = tl.where(a > 0, a, 1.0)
        k = b / a_safe
        cx, cy, cz = px - k * qx, py - k * qy, pz - k * qz
        disc = a * (0.25 - (cx * cx + cy * cy + cz * cz))
        hit = (disc >= 0) & (a > 0)
        sq = tl.sqrt(tl.maximum(disc, 0.0))
        c = (px * px + py * py + pz * pz) - 0.25
        qq = -(b + tl.where(b >= 0, sq, -sq))
        t0 = c / tl.where(qq == 0, 1.0, qq)
        t1 = qq / a_safe
        lo = tl.minimum(t0, t1)
        hi = tl.maximum(t0, t1)
        t = tl.where(lo > 0, lo, tl.where(hi > 0, hi, 3.0e38))
        return tl.where(hit, t, 3.0e38)

    # One kernel for every query, the mode a runtime argument: a render then compiles it
    # once (each compile is seconds of CPU; the mode's branches are outside the traversal
    # loop but for one flag in it). Counts, the stack depth and the mode are not
    # specialised on: Triton would otherwise compile a kernel for each of N == 1,
    # N % 16 == 0 and the rest, and the ray count changes every bounce.
    @triton.jit(do_not_specialize=["N", "S", "D", "mode"])
    def trace_kernel(o_ptr, d_ptr, tmax_ptr, n_ptr, left_ptr, lstart_ptr, lcount_ptr, v_ptr, stk_ptr, stkt_ptr,
                     out_t_ptr, out_j_ptr, out_b_ptr, path_ptr, c_ptr, rad_ptr, s_ptr, N, S, D, mode,
                     BLOCK: tl.constexpr):
        """Rays (o, d (N, 3), t_max (N,)) through the tree; ``mode`` :data:`CLOSEST` (0) or
        :data:`ANY` (1) writes (t, leaf-order triangle or -1, b1 b2) of the nearest or of a hit
        within (0, t_max) to ``out_t``, ``out_j``, ``out_b``; :data:`SHADOW` adds the row's
        contribution ``c`` (N, 3) to ``rad[path]`` where no sphere (S object maps of 12
        floats at ``s``) and no triangle blocks (0, t_max). Rows with t_max <= 0 trace
        nothing (they find no hit); zero contributions make no atomic add."""
        ray = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        inside = ray < N
        ox, oy, oz, dx, dy, dz = _load_rays(o_ptr, d_ptr, ray, inside)
        t_max = tl.load(tmax_ptr + ray, mask=inside, other=0.0)
        live = inside & (t_max > 0)
        blocked = live & (t_max != t_max)  # all false, of the lanes' shape
        for s in range(S):  # spheres first (S = 0 but for shadows): a few flops each, and they spare the traversal
            blocked = blocked | (live & (_unit_sphere_t(ox, oy, oz, dx, dy, dz, s_ptr + s * 12) < t_max))
        best_t, j, u, v = _traverse(ox, oy, oz, dx, dy, dz, t_max, live & ~blocked, n_ptr, left_ptr, lstart_ptr,
                                    lcount_ptr, v_ptr, stk_ptr, stkt_ptr, ray.to(tl.int64) * D, mode,
                                    BLOCK)
        if mode == 2:  # SHADOW
            lit = inside & ~blocked & (j < 0)
            p = tl.load(path_ptr + ray, mask=lit, other=0)
            for k in tl.static_range(3):
                c = tl.load(c_ptr + ray * 3 + k, mask=lit, other=0.0)
                tl.atomic_add(rad_ptr + p * 3 + k, c, mask=lit & (c != 0))
        else:
            tl.store(out_t_ptr + ray, best_t, mask=inside)
            tl.store(out_j_ptr + ray, j, mask=inside)
            tl.store(out_b_ptr + ray * 2 + 0, u, mask=inside)
            tl.store(out_b_ptr + ray * 2 + 1, v, mask=inside)


def trace_kernel_arguments(block: int = 32, warps: int = 1) -> tuple[tuple, dict]:
    """(args, kwargs) of a :func:`trace_kernel` launch as Triton's ``warmup`` takes them
    (a torch dtype for each tensor): every launch, whatever the tree, runs the kernel
    these compile. FMA contraction is asked for
    explicitly: the rounding docs/accel.md describes, whatever Triton's default."""
    f, i32, i64 = torch.float32, torch.int32, torch.int64
    args = (f, f, f, f, i32, i32, i32, f, i32, f, f, i32, f, i64, f, f, f, 1, 1, 1, CLOSEST)
    return args, {"BLOCK": int(block), "num_warps": int(warps), "enable_fp_fusion": True}


def precompile(device, block: int = 32, warps: int = 1) -> Future | None:
    """Compile :func:`trace_kernel` for ``device`` in the background
    (:func:`torchpt.triton_warmup.precompile`), once per process and shape; the future of
    its completion, or None where nothing is compiled. None of it depends on the tree,
    so it overlaps the BVH build."""
    args, kwargs = trace_kernel_arguments(block, warps)
    return triton_warmup.precompile(("trace", int(block), int(warps)), device,
                                    lambda: trace_kernel.warmup(*args, grid=(1,), **kwargs))


class TritonTriangles:
    """Packed float32 copies of a :class:`~torchpt.geometry.bvh_build.BVH` for the kernel.

    ``block`` rays per program and ``warps`` per program for every launch
    (:class:`~torchpt.options.TracerOptions`: ``triton_block``, ``triton_warps``).
    """

    def __init__(self, vertices: torch.Tensor, bvh: BVH, block: int = 32, warps: int = 1) -> None:
        if triton is None:
            raise RuntimeError("triton is not importable")
        self.bvh = bvh
        self.block, self.warps = int(block), int(warps)
        self._compiling = precompile(vertices.device, self.block, self.warps)
        self._options = trace_kernel_arguments(self.block, self.warps)[1]
        f32 = torch.float32
        self.nodes = torch.cat([bvh.node_min, bvh.node_max], 1).to(f32).contiguous()  # (Nn, 6)
        self.left = bvh.left.to(torch.int32).contiguous()
        self.lstart = bvh.leaf_start.to(torch.int32).contiguous()
        self.lcount = bvh.leaf_count.to(torch.int32).contiguous()
        v = vertices[bvh.prim_index]
        # Degenerate triangles get NaN corners: every comparison in the hit test is then
        # false, so they are never hit (as the NaN rows of the torch traversal).
        v = torch.where(degenerate_triangles(v)[:, None, None], float("nan"), v)
        self.v = v.to(f32).reshape(-1, 9).contiguous()  # leaf order
        self.prim_index = bvh.prim_index
        self.D = bvh.depth + 2
        self._spare = None  # see _unused

    @property
    def num_triangles(self) -> int:
        return int(self.prim_index.shape[0])

    def query(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor | None = None, any_hit: bool = False
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Same contract as :meth:`torchpt.geometry.bvh.TriangleBVH.query`."""
        out_t, out_j, out_b = self._launch(o, d, t_max, any_hit)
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

    def _launch(self, o, d, t_max, any_hit: bool):
        """The kernel: leaf-order (t (N,) float32, triangle (N,) int32 or -1, bary (N, 2))."""
        N = o.shape[0]
        dev = o.device
        tm = (torch.full((N,), float("inf"), device=dev) if t_max is None else t_max.to(torch.float32))
        out_t = torch.empty(N, device=dev, dtype=torch.float32)
        out_j = torch.empty(N, device=dev, dtype=torch.int32)
        out_b = torch.empty(N, 2, device=dev, dtype=torch.float32)
        if N:
            f, _, i64 = self._unused(dev)
            self._run(ANY if any_hit else CLOSEST, o.to(torch.float32), d.to(torch.float32), tm, out_t, out_j, out_b,
                      i64, f, f, f, 0)
        return out_t, out_j, out_b

    def _unused(self, dev) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """float32, int32 and int64 tensors for the pointers a mode does not read: of the
        dtypes the other modes pass there, so that every mode runs the same compiled kernel."""
        if self._spare is None or self._spare[0].device != dev:
            self._spare = tuple(torch.zeros(1, device=dev, dtype=t) for t in (torch.float32, torch.int32, torch.int64))
        return self._spare

    def wait_compiled(self) -> None:
        """Block until the background compile of :func:`precompile` has finished (a
        failed one is left to the launch, which compiles again and raises)."""
        if self._compiling is not None:
            triton_warmup.wait(self._compiling)
            self._compiling = None

    def _run(self, mode, o, d, t_max, out_t, out_j, out_b, path, contrib, radiance, spheres, S) -> None:
        self.wait_compiled()
        N = o.shape[0]
        stk = torch.empty(N * self.D, device=o.device, dtype=torch.int32)
        stkt = torch.empty(N * self.D, device=o.device, dtype=torch.float32)
        trace_kernel[(triton.cdiv(N, self.block),)](
            o.contiguous(), d.contiguous(), t_max.contiguous(), self.nodes, self.left, self.lstart, self.lcount,
            self.v, stk, stkt, out_t, out_j, out_b, path.contiguous(), contrib.contiguous(), radiance, spheres,
            N, S, self.D, mode, **self._options)

    def add_unoccluded(self, o, d, t_max, path, contrib, radiance, spheres) -> torch.Tensor:
        """Shadow rays (o, d (N, 3), t_max (N,)) in one kernel: ``radiance`` (P, 3)
        float32, with ``contrib[i]`` (N, 3) added in place at row ``path[i]`` (N,) where
        nothing (triangles, or the (S, 12) object maps ``spheres``) lies within
        (0, t_max[i]). Atomic adds: not differentiable, and the summation order varies."""
        N = o.shape[0]
        if N:
            f, i32, _ = self._unused(o.device)
            self._run(SHADOW, o, d, t_max, f, i32, f, path.to(torch.int64), contrib, radiance, spheres,
                      spheres.shape[0])
        return radiance


class TritonBVHIntersector(BVHIntersector):
    """The :class:`~torchpt.geometry.bvh.BVHIntersector` with its triangles in the Triton kernel.

    ``tris``: a :class:`TritonTriangles` (or, for the watertight test, which the kernel
    lacks, the torch :class:`~torchpt.geometry.bvh.TriangleBVH`), or None; ``spheres``
    as for the torch intersector. ``chunk`` only bounds the stack buffer.
    """

    def __init__(self, tris, spheres: SphereSet | None, chunk: int = 1 << 22) -> None:
        super().__init__(tris, spheres, chunk)
        self.kernel = tris if isinstance(tris, TritonTriangles) else None
        # One kernel launch of a fixed grid per query: a CUDA graph can hold it.
        self.capturable = self.kernel is not None or tris is None
        self._sphere_maps = None  # (S, 12) float32 for the shadow kernel, made on first use

    @classmethod
    def from_scene(cls, scene, watertight: bool = False, options: TracerOptions = TracerOptions(),
                   chunk: int = 1 << 22) -> "TritonBVHIntersector":
        """The kernel over ``scene``'s world-space triangles (one binned-SAH tree), and its spheres."""
        tri = scene.triangles
        tris = None
        if tri is not None and len(tri):
            if watertight:
                tris = TriangleBVH(tri.vertices, watertight=True, options=options)
            else:
                # The kernel does not depend on the tree: its compile starts before the
                # build, which it then overlaps.
                precompile(tri.vertices.device, options.triton_block, options.triton_warps)
                tris = TritonTriangles(tri.vertices, build_bvh(tri.vertices, max_leaf=LEAF_SIZE),
                                       options.triton_block, options.triton_warps)
        return cls(tris, SphereSet.from_scene(scene), chunk)

    def add_unoccluded(self, origin, direction, t_max, path, contrib, radiance) -> torch.Tensor:
        """See :func:`torchpt.geometry.queries.add_unoccluded`: in one kernel where the
        rows are float32 and need no gradient, else through :meth:`any_hit`."""
        if (self.kernel is None or radiance.dtype != torch.float32 or origin.dtype != torch.float32
                or contrib.dtype != torch.float32 or not radiance.is_contiguous()
                or (torch.is_grad_enabled() and (contrib.requires_grad or radiance.requires_grad))):
            return add_unoccluded_by_mask(self, origin, direction, t_max, path, contrib, radiance)
        if self._sphere_maps is None:
            sph = self.spheres
            self._sphere_maps = (torch.zeros(0, 12, device=origin.device) if sph is None else
                                 torch.cat([sph.A.reshape(-1, 9), sph.b], 1).to(torch.float32).contiguous())
        t_max, c = t_max.to(torch.float32), self.chunk  # chunks bound the stack buffer, as for queries
        for i in range(0, origin.shape[0], c):
            self.kernel.add_unoccluded(origin[i:i + c], direction[i:i + c], t_max[i:i + c], path[i:i + c],
                                       contrib[i:i + c], radiance, self._sphere_maps)
        return radiance
