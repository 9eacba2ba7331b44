"""Binned-SAH BVH over triangles, built level by level in torch and flattened to SoA tensors.

Build (pbrt-v4 ``cpu/aggregates.cpp``, binned SAH): nodes are split top-down, but a
whole *level* at a time, so the work is a handful of segment ops over all triangles
of all nodes of that level (no Python loop per node). Per level:

1. every triangle still in an open node is binned on all three axes by its centroid
   into ``bins`` equal slots of its node's centroid bounds;
2. per (node, axis, bin) counts and boxes come from one ``scatter_reduce`` each;
3. a prefix/suffix sweep (cumsum, cummin/cummax) gives the SAH cost of every split
   plane; the cheapest plane over the three axes wins;
4. a node becomes a leaf when it is small and a leaf is no dearer than the split (or
   when it cannot be split); otherwise its triangle range is stably partitioned in
   place with a segmented cumsum, and its two children are appended as a pair.

Leaves are contiguous ranges ``prim_index[leaf_start : leaf_start + leaf_count]``.
Children of node i are ``left[i]`` and ``left[i] + 1`` (``left = -1`` for a leaf).

The build runs in torch on the triangles' device, so the same code builds on CUDA.
The traversals are :mod:`torchpt.geometry.bvh` (torch) and
:mod:`torchpt.geometry.bvh_triton` (Triton).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

# SAH constants (pbrt-v4): intersecting a triangle costs 1, a traversal step 1/2.
TRAVERSAL_COST = 0.5

# Trees of at most this many triangles are built on the CPU whatever the triangles'
# device, then moved. A build is ~30 kinds of small kernels and a host sync per level,
# which a process's first render pays as first kernel loads and allocations on a GPU,
# where 2 CPU cores build 36 triangles in ~20 ms and 992 in ~30 ms. Larger trees stay
# on the GPU: every render builds its tree, and the CPU's time grows with it (3674
# triangles ~60 ms, 11k ~80 ms on 2 cores). docs/PERFORMANCE.md has the first renders.
CPU_BUILD_MAX_TRIANGLES = 1024


@dataclass
class BVH:
    """A flattened BVH with Nn nodes over T triangles.

    node_min, node_max (Nn, 3): node boxes. left (Nn,) int64: first child (the second is
    ``left + 1``), -1 for leaves. leaf_start, leaf_count (Nn,) int64: the leaf's range in
    ``prim_index`` (count 0 for inner nodes). prim_index (T,) int64: triangle ids in leaf
    order. depth: levels (root = 1), which bounds the traversal stack.
    """

    node_min: torch.Tensor
    node_max: torch.Tensor
    left: torch.Tensor
    leaf_start: torch.Tensor
    leaf_count: torch.Tensor
    prim_index: torch.Tensor
    depth: int
    max_leaf: int

    def to(self, device: torch.device | str) -> "BVH":
        """The same tree with its tensors on ``device``."""
        return dataclasses.replace(self, **{f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)
                                            if isinstance(getattr(self, f.name), torch.Tensor)})

    @property
    def num_nodes(self) -> int:
        return int(self.left.shape[0])

    def sah_cost(self) -> float:
        """pbrt's SAH cost of the tree, relative to the root area."""
        ext = (self.node_max - self.node_min).clamp_min(0).double()
        area = 2 * (ext[:, 0] * ext[:, 1] + ext[:, 1] * ext[:, 2] + ext[:, 2] * ext[:, 0])
        root = area[0].clamp_min(1e-300)
        inner = self.left >= 0
        return float((TRAVERSAL_COST * area[inner]).sum() / root
                     + (area[~inner] * self.leaf_count[~inner].double()).sum() / root)


def box_area(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Surface area of boxes (..., 3); 0 for empty boxes (lo > hi)."""
    e = (hi - lo).clamp_min(0)
    return 2 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0])


def build_bvh(vertices: torch.Tensor, bins: int = 16, max_leaf: int = 4, all_axes: bool = False,
              check: bool = False) -> BVH:
    """Binned-SAH BVH over triangles ``vertices`` (T, 3, 3), on their device.

    ``bins`` split candidates per axis, leaves of at most ``max_leaf`` triangles (more
    only where centroids coincide and no split separates them; then the range is split
    at its middle instead, so leaves still never exceed ``max_leaf``). ``all_axes`` bins
    on all three axes instead of only the widest centroid extent (pbrt's choice): a
    slightly lower SAH cost for about twice the build time. ``check`` runs
    :func:`check_invariants` after the build. Up to :data:`CPU_BUILD_MAX_TRIANGLES`
    the tree is built on the CPU and moved to the triangles' device. The boxes are not
    differentiated (ray queries are not).
    """
    vertices = vertices.detach()
    dev = vertices.device
    T = int(vertices.shape[0])
    if T == 0:
        raise ValueError("build_bvh needs at least one triangle")
    if dev.type != "cpu" and T <= CPU_BUILD_MAX_TRIANGLES:
        bvh = build_bvh(vertices.cpu(), bins, max_leaf, all_axes).to(dev)
        if check:
            check_invariants(bvh, vertices)
        return bvh
    # Boxes are min/max of the vertices themselves (exact, any dtype); binning needs no precision.
    tmin = vertices.amin(1)
    tmax = vertices.amax(1)
    cen = (0.5 * (tmin + tmax)).float()
    inf = float("inf")

    perm = torch.arange(T, device=dev)
    # Per-node outputs, appended level by level (lists of tensors, concatenated at the end).
    out_min, out_max, out_left, out_start, out_count = [], [], [], [], []
    # Open nodes of the current level: their ranges in ``perm`` and their global ids.
    lvl_start = torch.zeros(1, dtype=torch.int64, device=dev)
    lvl_count = torch.full((1,), T, dtype=torch.int64, device=dev)
    next_id = 1  # node ids given so far (the root is 0)
    depth = 0
    while lvl_start.numel():
        depth += 1
        A = lvl_start.numel()
        # -- which node each triangle of the level belongs to -------------------------------
        M = int(lvl_count.sum())
        # Bins per level: ``bins`` while nodes are big, fewer once they hold only a few
        # triangles each, so the (node, axis, bin) tables never outgrow the triangles.
        B = max(4, min(int(bins), M // A))
        node_of = torch.repeat_interleave(torch.arange(A, device=dev), lvl_count, output_size=M)
        seg_first = torch.cumsum(lvl_count, 0) - lvl_count
        pos = lvl_start[node_of] + (torch.arange(M, device=dev) - seg_first[node_of])
        tri = perm[pos]
        c = cen[tri]  # (M, 3)
        # -- centroid bounds per node, bins on all three axes -------------------------------
        cmin = torch.full((A, 3), inf, device=dev).scatter_reduce(0, node_of[:, None].expand(-1, 3), c, "amin")
        cmax = torch.full((A, 3), -inf, device=dev).scatter_reduce(0, node_of[:, None].expand(-1, 3), c, "amax")
        ext = cmax - cmin
        # Candidate axes: the largest centroid extent (pbrt) or all three (a little better SAH).
        ax = torch.arange(3, device=dev).expand(A, 3) if all_axes else ext.argmax(1, keepdim=True)  # (A, K)
        K = ax.shape[1]
        e_ax = ext.gather(1, ax)
        scale = torch.where(e_ax > 0, B / e_ax.clamp_min(1e-38), 0.0)
        b = ((c.gather(1, ax[node_of]) - cmin.gather(1, ax)[node_of]) * scale[node_of]).long().clamp_(0, B - 1)
        # Tables are bin-major (B, A, K, ...) so the sweep below walks contiguous slices.
        key = ((b * A + node_of[:, None]) * K + torch.arange(K, device=dev)).reshape(-1)  # (M*K,)
        cnt = torch.bincount(key, minlength=B * A * K).reshape(B, A, K)
        lo_v, hi_v = tmin[tri], tmax[tri]
        if K > 1:
            lo_v = lo_v[:, None, :].expand(-1, K, -1).reshape(-1, 3)
            hi_v = hi_v[:, None, :].expand(-1, K, -1).reshape(-1, 3)
        k3 = key[:, None].expand(-1, 3)
        bmin = torch.full((B * A * K, 3), inf, device=dev, dtype=tmin.dtype).scatter_reduce(0, k3, lo_v, "amin")
        bmax = torch.full((B * A * K, 3), -inf, device=dev, dtype=tmin.dtype).scatter_reduce(0, k3, hi_v, "amax")
        bmin, bmax = bmin.reshape(B, A, K, 3), bmax.reshape(B, A, K, 3)
        # The node box is the union of its bins on any one axis.
        nmin, nmax = bmin[:, :, 0].amin(0), bmax[:, :, 0].amax(0)  # (A, 3)
        # -- SAH sweep: plane s splits bins [0, s] | [s+1, B) (a loop over bins, not nodes) --
        lmin, lmax, rmin, rmax = [bmin[0]], [bmax[0]], [bmin[B - 1]], [bmax[B - 1]]
        for i in range(1, B - 1):
            lmin.append(torch.minimum(lmin[-1], bmin[i]))
            lmax.append(torch.maximum(lmax[-1], bmax[i]))
            rmin.append(torch.minimum(rmin[-1], bmin[B - 1 - i]))
            rmax.append(torch.maximum(rmax[-1], bmax[B - 1 - i]))
        lmin, lmax = torch.stack(lmin), torch.stack(lmax)  # (B-1, A, K, 3): bins [0, s]
        rmin, rmax = torch.stack(rmin[::-1]), torch.stack(rmax[::-1])  # bins [s+1, B)
        nl = torch.cumsum(cnt, 0)[:-1]
        nr = lvl_count[None, :, None] - nl
        cost = nl * box_area(lmin, lmax) + nr * box_area(rmin, rmax)
        cost = torch.where((nl > 0) & (nr > 0), cost, torch.full_like(cost, inf)).permute(1, 2, 0).reshape(A, -1)
        best_cost, best = cost.min(1)
        kbest, plane = best // (B - 1), best % (B - 1)
        best_cost = best_cost.double()
        node_area = box_area(nmin, nmax).double()
        split_cost = TRAVERSAL_COST + best_cost / node_area.clamp_min(1e-300)
        splittable = torch.isfinite(best_cost)
        n = lvl_count
        # Flat boxes (zero area) give NaN/inf ratios; the count rule still decides for them.
        leaf = (n == 1) | ((n <= max_leaf) & ~(split_cost < n.double()))
        # Ranges that no plane separates (coinciding centroids) and are too big: middle split.
        middle = ~leaf & ~splittable
        split = ~leaf
        # -- children: partition each split node's range in place ---------------------------
        S = int(split.sum())
        left = torch.full((A,), -1, dtype=torch.int64, device=dev)
        left[split] = next_id + 2 * torch.arange(S, device=dev)
        out_min.append(nmin)
        out_max.append(nmax)
        out_left.append(left)
        out_start.append(torch.where(leaf, lvl_start, 0))
        out_count.append(torch.where(leaf, lvl_count, 0))
        next_id += 2 * S
        if S == 0:
            break
        in_split = split[node_of]
        go_left = b.gather(1, kbest[node_of][:, None]).squeeze(1) <= plane[node_of]
        rank = torch.arange(M, device=dev) - seg_first[node_of]
        go_left = torch.where(middle[node_of], rank < lvl_count[node_of] // 2, go_left)
        # Stable partition: left ones keep their relative order at the front of the range.
        gl = go_left.long()
        csum_l = torch.cumsum(gl, 0)
        before_l = csum_l - gl - (csum_l - gl)[seg_first][node_of]  # lefts before me in my node
        n_left = torch.zeros(A, dtype=torch.int64, device=dev).index_add_(0, node_of, gl)
        before_r = rank - before_l  # rights before me
        new_pos = lvl_start[node_of] + torch.where(go_left, before_l, n_left[node_of] + before_r)
        sel = in_split
        perm[new_pos[sel]] = tri[sel]
        s_start, s_count, s_nl = lvl_start[split], lvl_count[split], n_left[split]
        lvl_start = torch.stack([s_start, s_start + s_nl], 1).reshape(-1)
        lvl_count = torch.stack([s_nl, s_count - s_nl], 1).reshape(-1)
    bvh = BVH(node_min=torch.cat(out_min), node_max=torch.cat(out_max), left=torch.cat(out_left),
              leaf_start=torch.cat(out_start), leaf_count=torch.cat(out_count), prim_index=perm,
              depth=depth, max_leaf=int(max(max_leaf, int(torch.cat(out_count).max()))))
    if check:
        check_invariants(bvh, vertices)
    return bvh


def check_invariants(bvh: BVH, vertices: torch.Tensor) -> None:
    """Raise ``AssertionError`` unless the tree is sound.

    Every triangle appears exactly once in ``prim_index`` and the leaf ranges tile it;
    every child box lies inside its parent's; every leaf box contains its triangles.
    """
    T = int(vertices.shape[0])
    Nn = bvh.num_nodes
    dev = vertices.device
    assert bvh.prim_index.shape == (T,)
    assert torch.equal(torch.sort(bvh.prim_index).values, torch.arange(T, device=dev)), "triangle not referenced once"
    inner = bvh.left >= 0
    leaf = ~inner
    assert bool((bvh.leaf_count[leaf] > 0).all()), "empty leaf"
    assert bool((bvh.leaf_count[inner] == 0).all())
    # Leaf ranges tile [0, T): sorted by start, each starts where the previous ended.
    st, order = torch.sort(bvh.leaf_start[leaf])
    ct = bvh.leaf_count[leaf][order]
    assert int(st[0]) == 0 and int(st[-1] + ct[-1]) == T and torch.equal(st[1:], (st + ct)[:-1]), "leaf ranges overlap"
    # Each non-root node is the child of exactly one parent.
    ch = torch.cat([bvh.left[inner], bvh.left[inner] + 1])
    assert torch.equal(torch.sort(ch).values, torch.arange(1, Nn, device=dev)), "bad child links"
    par = torch.nonzero(inner).squeeze(1).repeat(2)
    assert bool((bvh.node_min[ch] >= bvh.node_min[par]).all() and (bvh.node_max[ch] <= bvh.node_max[par]).all()), \
        "child box outside parent"
    li = torch.nonzero(leaf).squeeze(1)
    node = torch.repeat_interleave(li, bvh.leaf_count[li])
    first = torch.cumsum(bvh.leaf_count[li], 0) - bvh.leaf_count[li]
    pos = bvh.leaf_start[node] + torch.arange(T, device=dev) - torch.repeat_interleave(first, bvh.leaf_count[li])
    tri = bvh.prim_index[pos]
    assert bool((vertices[tri].amin(1) >= bvh.node_min[node]).all()
                and (vertices[tri].amax(1) <= bvh.node_max[node]).all()), "triangle outside its leaf box"
