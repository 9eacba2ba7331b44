"""Binned-SAH BVH over triangles, flattened to SoA tensors, and its torch traversal.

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

Traversal (:class:`TriangleBVH`, :data:`VARIANTS`): by default a wavefront of (ray,
node) pairs over a W-wide collapse of this tree, one tree level per step
(:mod:`torchpt.geometry.bvh_wide`). The per-node traversals are kept beside it: a
wavefront over rays, each with a current node and a stack tensor (N, depth) of (node,
t_near). Every iteration each live ray handles its node: an inner node's two child
boxes are tested (pruned by the ray's best t), the ray moves to the nearer child hit
and pushes the farther one; a leaf's triangles are tested together. After a leaf or a
double miss the ray pops, skipping entries no nearer than its best hit; rays with empty
stacks drop out. There is no Python loop over rays or nodes, only over iterations (or
steps). Degenerate triangles (collinear corners) are never hit.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from torchpt.geometry import kernels

if TYPE_CHECKING:
    from torchpt.geometry.bvh_wide import WideBVH

# SAH constants (pbrt-v4): intersecting a triangle costs 1, a traversal step 1/2.
TRAVERSAL_COST = 0.5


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



def _no_hits(N, t_max, dev, dt):
    """Initial traversal state: best t (t_max or inf), triangle -1, barycentrics 0."""
    best_t = torch.full((N,), float("inf"), device=dev, dtype=dt) if t_max is None else t_max.to(dt).clone()
    return best_t, torch.full((N,), -1, device=dev, dtype=torch.int64), torch.zeros(N, 2, device=dev, dtype=dt)

def _area(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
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
    :func:`check_invariants` after the build.
    """
    dev = vertices.device
    T = int(vertices.shape[0])
    if T == 0:
        raise ValueError("build_bvh needs at least one triangle")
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
        cost = nl * _area(lmin, lmax) + nr * _area(rmin, rmax)
        cost = torch.where((nl > 0) & (nr > 0), cost, torch.full_like(cost, inf)).permute(1, 2, 0).reshape(A, -1)
        best_cost, best = cost.min(1)
        kbest, plane = best // (B - 1), best % (B - 1)
        best_cost = best_cost.double()
        node_area = _area(nmin, nmax).double()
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


# ----------------------------------------------------------------------------------------------
# Traversal
# ----------------------------------------------------------------------------------------------
VARIANTS = ("wavefront", "sweep", "subset", "masked")


def default_variant(device) -> str:
    """The traversal :meth:`TriangleBVH.query` uses on ``device`` unless told otherwise.

    CPU: ``wavefront`` (probe, then sweep), 3-6x faster than ``subset``, the fastest of
    the per-node traversals there (docs/PERFORMANCE_accel.md). Other devices: ``sweep``,
    which takes the fewest steps (about the wide tree's depth), so the fewest kernel
    launches and host syncs; ``masked`` (one node per ray per iteration) was launch-bound
    at 3.3 Mrays/s on an H100. ``scripts/bench_accel.py --backends
    torch_wavefront,torch_sweep`` compares them on a device.
    """
    return "wavefront" if torch.device(device).type == "cpu" else "sweep"


def default_width(device) -> int:
    """Wide-node width of the wavefront traversals on ``device`` (docs/accel.md).

    CPU: 4 (widths 3 to 6 measured within 6 %; 8 is ~10 % slower: more box tests per
    ray). Other devices: 8, the shallowest tree (fewest steps, so fewest launches).
    """
    return 4 if torch.device(device).type == "cpu" else 8


class TriangleBVH:
    """Closest- and any-hit queries against triangles through a :class:`BVH` (torch).

    Triangles are stored in leaf order (``tri_rows``), so a leaf is a contiguous slice.
    ``watertight`` selects the Woop–Benthin–Wald test over Möller–Trumbore. The
    traversal is chosen per query (see :meth:`query`), or for all queries by setting
    ``variant``, ``width`` and ``dense``.
    """

    def __init__(self, vertices: torch.Tensor, bvh: BVH | None = None, watertight: bool = False,
                 **build_kw) -> None:
        self.bvh = bvh if bvh is not None else build_bvh(vertices, **build_kw)
        v = vertices[self.bvh.prim_index]
        self.v = v  # (T, 3, 3) in leaf order; the watertight test wants the corners themselves
        self.watertight = watertight
        self.T = int(vertices.shape[0])
        self.degenerate = kernels.degenerate_triangles(v)  # (T,) leaf order: never hit
        # What the triangle test reads, one row per triangle (leaf order) so a test gathers
        # one row: the corners (watertight) or v0 and the edges e1, e2 (Moller-Trumbore).
        # Degenerate triangles get NaN rows: every comparison of either test is then false,
        # so they are never hit even where no mask is applied (as in the Triton kernel).
        rows = v.reshape(-1, 9) if watertight else torch.cat([v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]], 1)
        self.tri_rows = torch.where(self.degenerate[:, None], float("nan"), rows).contiguous()
        self.masked: bool | None = None  # legacy switch: True = "masked", False = "subset"
        self.variant: str | None = None  # traversal (see VARIANTS); None: the device's default
        self.width: int | None = None  # wide-node width of "wavefront"/"sweep"; None: the device's default
        self.dense: bool | None = None  # their masked (sync-free) leaf tests; None: off on CPU, on elsewhere
        self.compile = False  # their slab and triangle tests through torch.compile (``compile: true``)
        self._wide: dict = {}  # width -> WideBVH, collapsed on first use

    @functools.cached_property
    def _child_boxes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Both children's boxes stored with the parent (Nn, 2, 3) each, for the per-node
        traversals: one gather per inner-node visit."""
        b = self.bvh
        kids = torch.where(b.left >= 0, b.left, 0)[:, None] + torch.arange(2, device=b.left.device)
        kids = kids.clamp_max(b.num_nodes - 1)
        return b.node_min[kids], b.node_max[kids]

    def _tri(self, o, d, j):
        """(t, b1, b2) of rays o, d (..., 3) against leaf-order triangles j (...), e.g. (n, 1, 3) and (n, L)."""
        return kernels.ray_triangle_rows(o, d, self.tri_rows, j, self.watertight)

    def _compiled(self, test: str):
        """The compiled ``"slab"`` or ``"leaf"`` (triangle) test of the wavefront traversals
        when ``compile`` is set, else None; built once per tree."""
        if not self.compile:
            return None
        built = self.__dict__.setdefault("_compiled_tests", {})
        if test not in built:
            from torchpt.geometry import bvh_wide
            built[test] = {"slab": bvh_wide.compiled_slab_test, "leaf": bvh_wide.compiled_leaf_test}[test]()
        return built[test]

    def wide(self, width: int) -> "WideBVH":
        """The ``width``-wide collapse of the tree (built once per width)."""
        from torchpt.geometry.bvh_wide import collapse
        if width not in self._wide:
            self._wide[width] = collapse(self.bvh, self.v, width)
        return self._wide[width]

    def query(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor | None = None, any_hit: bool = False,
              masked: bool | None = None, variant: str | None = None, width: int | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rays o, d (N, 3) -> (t (N,), tri (N,) int64 original id or -1, bary (N, 2)).

        Closest hit within (0, t_max) (t_max None: unbounded). With ``any_hit`` the ray
        stops at its first hit found (t and tri then name *a* hit, not the closest).
        ``variant`` picks the traversal (:data:`VARIANTS`; default :func:`default_variant`
        of the device): ``wavefront`` and ``sweep`` walk (ray, node) pairs of the
        ``width``-wide collapse (:mod:`torchpt.geometry.bvh_wide`) with and without the
        depth-first probe; ``subset`` and ``masked`` walk the binary tree one node per ray
        per iteration (the masked one in fixed-shape tensors, one sync per iteration;
        the subset one gathering only the rays each branch needs; these two visit the
        same nodes in the same order and return identical results). ``masked`` (bool)
        is the older switch between the last two.
        """
        if variant is None and masked is not None:
            variant = "masked" if masked else "subset"
        if variant is None:
            variant = self.variant
        if variant is None and self.masked is not None:
            variant = "masked" if self.masked else "subset"
        variant = variant or default_variant(o.device)
        if variant not in VARIANTS:
            raise ValueError(f"unknown BVH traversal {variant!r}; known: {', '.join(VARIANTS)}")
        if variant in ("wavefront", "sweep"):
            from torchpt.geometry.bvh_wide import wavefront_query
            w = width or self.width or default_width(o.device)
            best_t, best_j, best_b = wavefront_query(self, self.wide(w), o, d, t_max, any_hit,
                                                     probe=variant == "wavefront", dense=self.dense,
                                                     slab=self._compiled("slab"), leaf=self._compiled("leaf"))
            return self._finish(best_t, best_j, best_b, t_max)
        if variant == "masked":
            best_t, best_j, best_b = self._query_masked(o, d, t_max, any_hit)
            return self._finish(best_t, best_j, best_b, t_max)
        bvh = self.bvh
        N = o.shape[0]
        dev, dt = o.device, o.dtype
        best_t, best_j, best_b = _no_hits(N, t_max, dev, dt)
        if N == 0:
            return best_t, best_j, best_b
        inv_d = 1.0 / d
        D = bvh.depth + 2
        stack = torch.zeros(N, D, dtype=torch.int64, device=dev)
        stack_t = torch.zeros(N, D, dtype=dt, device=dev)
        sp = torch.zeros(N, dtype=torch.int64, device=dev)
        # Each live ray has a current node; it descends straight into the nearer child hit
        # and pushes only the farther one, so the stack is touched once per fork, not per node.
        cur = torch.zeros(N, dtype=torch.int64, device=dev)
        tn, _, h = kernels.ray_aabb(o, inv_d, bvh.node_min[0], bvh.node_max[0])
        live = torch.nonzero(h & (tn < best_t)).squeeze(1)
        L = bvh.max_leaf
        ar_L = torch.arange(L, device=dev)
        cmin, cmax = self._child_boxes
        left, lstart, lcount = bvh.left, bvh.leaf_start, bvh.leaf_count
        Tm1 = self.T - 1
        while live.numel():
            node = cur[live]
            lft = left[node]
            is_leaf = lft < 0
            # -- leaves: all (up to L) triangles at once; then the ray pops -------------------
            rl, nl = live[is_leaf], node[is_leaf]
            pop = [rl]
            if rl.numel():
                j = lstart[nl, None] + ar_L
                valid = ar_L < lcount[nl, None]
                j = torch.where(valid, j, 0).clamp_max(Tm1)
                valid = valid & ~self.degenerate[j]
                t, b1, b2 = self._tri(o[rl, None], d[rl, None], j)
                t = torch.where(valid, t, float("inf"))
                tmin, k = t.min(1)
                better = tmin < best_t[rl]
                rb = rl[better]
                kb = k[better, None]
                best_t[rb] = tmin[better]
                best_j[rb] = j[better].gather(1, kb).squeeze(1)
                best_b[rb] = torch.stack([b1[better].gather(1, kb).squeeze(1), b2[better].gather(1, kb).squeeze(1)], 1)
                if any_hit:
                    sp[rb] = 0
            # -- inner nodes: both children; go to the near one, push the far one ------------
            inner = ~is_leaf
            ri, c0 = live[inner], lft[inner]
            if ri.numel():
                ni = node[inner]
                t0, _, hc = kernels.ray_aabb(o[ri, None], inv_d[ri, None], cmin[ni], cmax[ni])  # (m, 2)
                hc = hc & (t0 < best_t[ri, None])
                first = torch.where(hc[:, 0] & hc[:, 1], (t0[:, 1] < t0[:, 0]).long(), (~hc[:, 0]).long())
                go = hc[:, 0] | hc[:, 1]
                cur[ri[go]] = (c0 + first)[go]
                both = hc[:, 0] & hc[:, 1]
                rk = ri[both]
                spk = sp[rk]
                stack[rk, spk] = (c0 + 1 - first)[both]
                stack_t[rk, spk] = t0.gather(1, (1 - first)[:, None]).squeeze(1)[both]
                sp[rk] = spk + 1
                pop.append(ri[~go])
                nxt = [ri[go]]
            else:
                nxt = []
            # -- pop for rays that finished a leaf or missed both children --------------------
            # Entries no nearer than the best hit so far are skipped in the same iteration.
            rp = torch.cat(pop)
            while rp.numel():
                rp = rp[sp[rp] > 0]
                if not rp.numel():
                    break
                s_ = sp[rp] - 1
                sp[rp] = s_
                ok = stack_t[rp, s_] < best_t[rp]
                ro = rp[ok]
                cur[ro] = stack[ro, s_[ok]]
                nxt.append(ro)
                rp = rp[~ok]
            live = torch.cat(nxt) if nxt else live[:0]
        return self._finish(best_t, best_j, best_b, t_max)

    def _finish(self, best_t, best_j, best_b, t_max):
        """Leaf-order triangle index -> original id; t back to inf where nothing was hit."""
        hit = best_j >= 0
        tri = torch.where(hit, self.bvh.prim_index[best_j.clamp_min(0)], -1)
        if t_max is not None:
            best_t = torch.where(hit, best_t, float("inf"))
        return best_t, tri, best_b


class BVHIntersector:
    """The :class:`~torchpt.geometry.intersect.Intersector` over a torch-traversed BVH.

    Triangles go through the BVH, spheres through the shared brute-force
    :class:`~torchpt.geometry.intersect.SphereSet`, exactly as in ``BruteForce``.
    ``chunk`` bounds the rays traversed at once (the stack is (chunk, depth)).
    """

    def __init__(self, scene, watertight: bool = False, chunk: int = 1 << 20, **build_kw) -> None:
        from torchpt.geometry.intersect import SphereSet
        tri = scene.triangles
        self.num_triangles = 0 if tri is None else len(tri)
        self.tris = TriangleBVH(tri.vertices, watertight=watertight, **build_kw) if self.num_triangles else None
        self.spheres = SphereSet.from_scene(scene)
        self.chunk = int(chunk)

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

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor):
        from torchpt.geometry.intersect import _empty_hits
        from torchpt.rays import HitBatch
        best = _empty_hits(origin.shape[0], origin.device, origin.dtype)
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


def _masked_query(self: TriangleBVH, o, d, t_max, any_hit):
    """The traversal of :meth:`TriangleBVH.query` with masks instead of per-branch subsets.

    State of the live rays is kept compacted (rows of ``ids``); every row runs both
    branches (leaf triangles and child boxes) and keeps the one its node needs, so there
    are no ``nonzero`` syncs inside an iteration, only the live count once per
    iteration (compaction happens when fewer than 60 % of the rows are live). A ray that
    finished a leaf or missed both children pops one entry per iteration; a pruned entry
    leaves it pending for the next.
    """
    bvh = self.bvh
    N = o.shape[0]
    dev, dt = o.device, o.dtype
    best_t, best_j, best_b = _no_hits(N, t_max, dev, dt)
    if N == 0:
        return best_t, best_j, best_b
    inv_d = 1.0 / d
    tn, _, h = kernels.ray_aabb(o, inv_d, bvh.node_min[0], bvh.node_max[0])
    ids = torch.nonzero(h & (tn < best_t)).squeeze(1)
    O, Dr, I = o[ids], d[ids], inv_d[ids]
    BT, BJ, BB = best_t[ids], best_j[ids], best_b[ids]
    m = ids.numel()
    D = bvh.depth + 2
    CUR = torch.zeros(m, dtype=torch.int64, device=dev)
    SP = torch.zeros(m, dtype=torch.int64, device=dev)
    STK = torch.zeros(m, D, dtype=torch.int64, device=dev)
    STKT = torch.zeros(m, D, dtype=dt, device=dev)
    PEND = torch.zeros(m, dtype=torch.bool, device=dev)
    ALIVE = torch.ones(m, dtype=torch.bool, device=dev)
    L = bvh.max_leaf
    ar_L = torch.arange(L, device=dev)
    Tm1 = self.T - 1
    inf = float("inf")
    while m:
        work = ALIVE & ~PEND
        lft = bvh.left[CUR]
        leaf = work & (lft < 0)
        inner = work & (lft >= 0)
        # -- leaf branch -----------------------------------------------------------------------
        valid = leaf[:, None] & (ar_L < bvh.leaf_count[CUR][:, None])
        j = torch.where(valid, bvh.leaf_start[CUR][:, None] + ar_L, 0).clamp_max(Tm1)
        valid = valid & ~self.degenerate[j]
        t, b1, b2 = self._tri(O[:, None], Dr[:, None], j)
        t = torch.where(valid, t, inf)
        tmin, k = t.min(1)
        better = tmin < BT
        BT = torch.where(better, tmin, BT)
        BJ = torch.where(better, j.gather(1, k[:, None]).squeeze(1), BJ)
        BB = torch.where(better[:, None], torch.stack([b1.gather(1, k[:, None]).squeeze(1),
                                                       b2.gather(1, k[:, None]).squeeze(1)], 1), BB)
        # -- inner branch: near child next, far child pushed when both are hit ---------------
        cmin, cmax = self._child_boxes
        t0, _, hc = kernels.ray_aabb(O[:, None], I[:, None], cmin[CUR], cmax[CUR])
        hc = hc & (t0 < BT[:, None]) & inner[:, None]
        both = hc[:, 0] & hc[:, 1]
        go = hc[:, 0] | hc[:, 1]
        first = torch.where(both, (t0[:, 1] < t0[:, 0]).long(), (~hc[:, 0]).long())
        c0 = lft.clamp_min(0)
        CUR = torch.where(go, c0 + first, CUR)
        slot = SP[:, None]
        STK.scatter_(1, slot, torch.where(both, c0 + 1 - first, STK.gather(1, slot).squeeze(1))[:, None])
        far_t = t0.gather(1, (1 - first)[:, None]).squeeze(1)
        STKT.scatter_(1, slot, torch.where(both, far_t, STKT.gather(1, slot).squeeze(1))[:, None])
        SP = SP + both.long()
        # -- pop: one attempt per pending ray -------------------------------------------------
        PEND = PEND | leaf | (inner & ~go)
        if any_hit:
            ALIVE = ALIVE & (BJ < 0)
        ALIVE = ALIVE & ~(PEND & (SP == 0))
        can = PEND & ALIVE
        SP = SP - can.long()
        slot = SP.clamp_min(0)[:, None]
        e = STK.gather(1, slot).squeeze(1)
        ok = can & (STKT.gather(1, slot).squeeze(1) < BT)
        CUR = torch.where(ok, e, CUR)
        PEND = can & ~ok
        # -- retire finished rays; compact when the rows are mostly dead ----------------------
        n_live = int(ALIVE.sum())
        if n_live < 0.6 * m:
            dead = ~ALIVE
            best_t[ids[dead]], best_j[ids[dead]], best_b[ids[dead]] = BT[dead], BJ[dead], BB[dead]
            keep = torch.nonzero(ALIVE).squeeze(1)
            ids, O, Dr, I, BT, BJ, BB = ids[keep], O[keep], Dr[keep], I[keep], BT[keep], BJ[keep], BB[keep]
            CUR, SP, STK, STKT, PEND = CUR[keep], SP[keep], STK[keep], STKT[keep], PEND[keep]
            ALIVE = ALIVE[keep]
            m = n_live
    best_t[ids], best_j[ids], best_b[ids] = BT, BJ, BB
    return best_t, best_j, best_b


TriangleBVH._query_masked = _masked_query
