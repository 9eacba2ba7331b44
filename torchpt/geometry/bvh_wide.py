"""A wide (W-ary) BVH collapsed from the binary one, and its wavefront traversal in torch.

Collapse (:func:`collapse`): first every leaf of the binary tree is split until it
holds one triangle (halves of its range, boxes from the triangles' own boxes). Then,
top-down one level at a time, each wide node starts from its binary node's two
children and repeatedly opens the inner child of largest surface area, replacing it by
its two children, until it has W slots (Ylitie, Karras and Laine 2017 collapse the same
way). A slot holds an inner node (the id of a wide node of the next level), a
triangle (its position in leaf order), or nothing (box [inf, inf], which no ray hits:
its entry distance is inf). Wide nodes are numbered level by level.

Storage is SoA and *column-major*: ``box`` (2*3*W, Nw) holds the row (min/max, axis,
slot) for every node, ``ref`` (W, Nw) the slots' references. The traversal gathers
columns for a batch of (ray, node) pairs, so every arithmetic op afterwards runs over
long contiguous rows (pairs innermost) instead of a tiny trailing dimension.

Traversal (:func:`wavefront_query`): a wavefront of (ray, node) *pairs*. Each step
tests all W child boxes of every pair at once (slab test, culled by the ray's best t
so far), tests the triangles of the hit triangle slots (one triangle per pair, no
padding) and lowers each ray's best t with ``scatter_reduce('amin')``, then emits a
pair for every hit inner child still nearer than that best t. So the number of steps is
about the tree depth (16 for 4-wide over 871k triangles), not the number of nodes a
ray visits. Two phases (``probe=True``):

1. *probe*: every ray follows only its nearest hit inner child (one pair per ray, but
   for exact ties) and defers the others, with their entry distance; this is a greedy
   depth-first descent that finds a first hit for many rays and so a bound for culling;
2. *sweep*: the deferred pairs still nearer than their ray's best t, breadth first
   until none is left.

``probe=False`` is the plain breadth-first sweep from the root (fewer steps, more
pairs). The probe runs on CPUs, where a step costs its arithmetic: 1.0-1.4x faster
than the sweep alone on the dragons and the bunny (docs/PERFORMANCE_accel.md). Other
devices sweep, where a step costs its launches and host syncs: on an H100 (width 4,
dragon_871k) the sweep traced 32.6 Mrays/s against the probe's 21.4. Any-hit stops a
ray at its first hit: its culling bound drops to 0.
Host syncs: the ``nonzero`` calls, two per step on the GPU (three in the probe), none
per node visited.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from torchpt.compiling import compiled_or_eager
from torchpt.geometry import kernels
from torchpt.geometry.bvh_build import BVH, box_area

INF = float("inf")


def _nonzero(mask: torch.Tensor) -> torch.Tensor:
    """Flat indices (int64) of the True entries of ``mask``, in order.

    On the CPU through numpy: ``torch.nonzero`` there costs ~4 ns per input element
    (torch 2.13, one thread), ``numpy.flatnonzero`` ~0.6 ns, and the traversal compacts
    a few masks per step. On other devices ``torch.nonzero`` (one host sync).
    """
    if mask.device.type == "cpu":
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return mask.reshape(-1).nonzero().squeeze(1)


@dataclass
class WideBVH:
    """A W-wide BVH of Nw nodes (root 0) over triangles in leaf order.

    box (2*3*W, Nw): child boxes, row ``(m * 3 + axis) * W + slot`` for m = 0 (min) and
    1 (max); empty slots are [inf, inf]. ref (W, Nw) int64: ``k >= 0`` inner child (wide
    node k), ``k <= -2`` triangle ``-2 - k`` (leaf order), ``-1`` empty. depth: levels.
    """

    box: torch.Tensor
    ref: torch.Tensor
    width: int
    depth: int

    @property
    def num_nodes(self) -> int:
        return int(self.ref.shape[1])

    def box_as(self, dtype: torch.dtype) -> torch.Tensor:
        """``box`` in ``dtype`` (rays of another dtype than the scene's; the copy is kept)."""
        if self.box.dtype == dtype:
            return self.box
        cache = self.__dict__.setdefault("_box_as", {})
        if dtype not in cache:
            cache[dtype] = self.box.to(dtype)
        return cache[dtype]


def _single_triangle_leaves(bvh, v):
    """The binary tree of ``bvh`` with every leaf split (in halves) down to one triangle.

    ``v`` (T, 3, 3): the triangles in leaf order (``vertices[bvh.prim_index]``).

    Returns (left, start, node_min, node_max): ``left`` -1 for leaves, ``start`` the
    leaf's triangle position in leaf order. New nodes are appended as sibling pairs.
    """
    left, start, count = bvh.left.clone(), bvh.leaf_start.clone(), bvh.leaf_count.clone()
    nmin, nmax = bvh.node_min, bvh.node_max
    tmin, tmax = v.amin(1).to(nmin.dtype), v.amax(1).to(nmin.dtype)
    dev = left.device
    mins, maxs = [nmin], [nmax]
    while True:
        big = torch.nonzero(count > 1).squeeze(1)
        if not big.numel():
            break
        n0, S = left.numel(), big.numel()
        c, s = count[big], start[big]
        h = c // 2
        left[big] = n0 + 2 * torch.arange(S, device=dev)
        cs = torch.stack([s, s + h], 1).reshape(-1)
        cc = torch.stack([h, c - h], 1).reshape(-1)
        ar = torch.arange(int(cc.max()), device=dev)
        idx = (cs[:, None] + ar).clamp_max(tmin.shape[0] - 1)
        valid = (ar < cc[:, None])[..., None]
        mins.append(torch.where(valid, tmin[idx], INF).amin(1))
        maxs.append(torch.where(valid, tmax[idx], -INF).amax(1))
        count[big] = 0
        left = torch.cat([left, torch.full((2 * S,), -1, dtype=left.dtype, device=dev)])
        start = torch.cat([start, cs])
        count = torch.cat([count, cc])
    return left, start, torch.cat(mins), torch.cat(maxs)


def collapse(bvh: BVH, leaf_vertices: torch.Tensor, width: int = 4, check: bool = False) -> WideBVH:
    """The W-wide BVH (``width`` >= 2) over the leaf order of the binary ``bvh``.

    ``leaf_vertices`` (T, 3, 3): the triangles in leaf order (``vertices[bvh.prim_index]``).
    ``check`` runs :func:`check_wide_invariants` on the result.
    """
    W = int(width)
    if W < 2:
        raise ValueError(f"collapse: width must be at least 2, got {W}")
    left, start, nmin, nmax = _single_triangle_leaves(bvh, leaf_vertices)
    dev = left.device
    inner = left >= 0
    area = box_area(nmin, nmax)
    levels = []
    if not bool(inner[0]):  # a one-triangle tree: the root holds that triangle
        levels.append(torch.tensor([[0] + [-1] * (W - 1)], device=dev))
    else:
        frontier = torch.zeros(1, dtype=torch.int64, device=dev)
        while frontier.numel():
            A = frontier.numel()
            slots = torch.full((A, W), -1, dtype=torch.int64, device=dev)
            slots[:, 0] = left[frontier]
            slots[:, 1] = left[frontier] + 1
            for n in range(2, W):
                # Open the inner slot of largest area (its two children take its slot and slot n).
                s = slots.clamp_min(0)
                openable = (slots >= 0) & inner[s]
                pick = torch.where(openable, area[s], -1).argmax(1, keepdim=True)
                can = openable.gather(1, pick)
                c = slots.gather(1, pick)
                lc = left[c.clamp_min(0)]
                slots.scatter_(1, pick, torch.where(can, lc, c))
                slots[:, n:n + 1] = torch.where(can, lc + 1, -1)
            levels.append(slots)
            s = slots.clamp_min(0)
            frontier = slots[(slots >= 0) & inner[s]]  # row-major: the next level's numbering
    refs, lo, hi = [], [], []
    first = 0
    for slots in levels:
        A = slots.shape[0]
        s = slots.clamp_min(0)
        is_inner = (slots >= 0) & inner[s]
        node_id = first + A + torch.cumsum(is_inner.reshape(-1), 0).reshape(A, W) - 1
        refs.append(torch.where(is_inner, node_id, torch.where(slots >= 0, -2 - start[s], -1)))
        empty = (slots < 0)[..., None]
        lo.append(torch.where(empty, INF, nmin[s]))  # (A, W, 3)
        hi.append(torch.where(empty, INF, nmax[s]))
        first += A
    box = torch.stack([torch.cat(lo), torch.cat(hi)])  # (2, Nw, W, 3)
    Nw = box.shape[1]
    box = box.permute(0, 3, 2, 1).reshape(2 * 3 * W, Nw).contiguous()
    wide = WideBVH(box=box, ref=torch.cat(refs).t().contiguous(), width=W, depth=len(levels))
    if check:
        check_wide_invariants(wide, leaf_vertices)
    return wide


def check_wide_invariants(wide: WideBVH, leaf_vertices: torch.Tensor) -> None:
    """Raise ``AssertionError`` unless ``wide`` is sound over ``leaf_vertices`` (T, 3, 3).

    Every triangle is in exactly one slot and every node but the root in exactly one;
    a triangle slot's box contains its triangle; an inner slot's box contains all its
    node's slot boxes; empty slots hold the box [inf, inf].
    """
    W, Nw, T = wide.width, wide.num_nodes, int(leaf_vertices.shape[0])
    dev = wide.ref.device
    ref = wide.ref  # (W, Nw)
    box = wide.box.view(2, 3, W, Nw)
    lo, hi = box[0].permute(2, 1, 0), box[1].permute(2, 1, 0)  # (Nw, W, 3)
    r = ref.t()  # (Nw, W)
    tri = r <= -2
    assert torch.equal(torch.sort(-2 - r[tri]).values, torch.arange(T, device=dev)), "triangle not in exactly one slot"
    inner = r >= 0
    assert torch.equal(torch.sort(r[inner]).values, torch.arange(1, Nw, device=dev)), "node not in exactly one slot"
    empty = r == -1
    assert bool((lo[empty] == INF).all() and (hi[empty] == INF).all()), "empty slot with a finite box"
    v = leaf_vertices[-2 - r[tri]].to(lo.dtype)
    assert bool((lo[tri] <= v.amin(1)).all() and (hi[tri] >= v.amax(1)).all()), "triangle outside its slot box"
    child = r[inner]
    used = ~empty[child]  # (n, W): the child node's non-empty slots
    inside = (lo[child] >= lo[inner][:, None]) & (hi[child] <= hi[inner][:, None])  # (n, W, 3)
    assert bool(inside.all(-1)[used].all()), "slot box outside its parent slot's box"


def _slab_test(box, pn, pr, oT, iT, bound, W: int, scale: float, on_plane_possible: bool, fused: bool = False):
    """Slab test of all W child boxes of P (ray ``pr``, node ``pn``) pairs.

    box (2*3*W, Nw), oT/iT (3, N) ray origins and reciprocal directions, bound (N,) the
    rays' culling bounds. Returns (tn (W, P): entry distance, hit (W, P) bool: the slot's
    box is entered before the ray's bound). Eagerly it works in place on the gathered
    boxes (fewer fresh pages); ``fused`` is the out-of-place form that ``torch.compile``
    turns into one kernel.
    """
    P = pr.shape[0]
    b = box.index_select(1, pn).view(2, 3, W, P)
    o_, i_ = oT.index_select(1, pr).view(1, 3, 1, P), iT.index_select(1, pr).view(1, 3, 1, P)
    # tn <= t_far * scale and tn < bound, as one comparison against min(t_far * scale, lim).
    lim = torch.nextafter(bound.index_select(0, pr), torch.full_like(bound[:1], -INF))
    if fused:
        b = (b - o_) * i_
        lo, hi = torch.minimum(b[0], b[1]), torch.maximum(b[0], b[1])
        if on_plane_possible:
            lo = lo.nan_to_num(nan=-INF, posinf=INF, neginf=-INF)
            hi = hi.nan_to_num(nan=INF, posinf=INF, neginf=-INF)
        tn = lo.amax(0).clamp_min(0)  # (W, P)
        tf = torch.minimum(hi.amin(0) * scale, lim)
    else:
        b.sub_(o_).mul_(i_)
        lo = torch.minimum(b[0], b[1])
        hi = torch.maximum(b[0], b[1], out=b[0])
        if on_plane_possible:
            lo.nan_to_num_(nan=-INF, posinf=INF, neginf=-INF)
            hi.nan_to_num_(nan=INF, posinf=INF, neginf=-INF)
        tn = lo.amax(0).clamp_min_(0)
        tf = hi.amin(0).mul_(scale)
        torch.minimum(tf, lim, out=tf)
    return tn, tn <= tf


def compiled_slab_test(dynamic: bool | None = True):
    """:func:`_slab_test` through torch.compile (``compile: true``; ``dynamic`` as
    ``TracerOptions.compile_dynamic``), eager if that fails."""
    return compiled_or_eager(functools.partial(_slab_test, fused=True), "the BVH slab test", dynamic)


def _leaf_test(tri_rows, o, d, lr, j, is_tri, best_t, watertight: bool):
    """Rays ``lr`` (n,) against leaf-order triangles ``j`` (n,) (rows of ``tri_rows``
    (T, 9)): t (n,) where strictly nearer than the ray's ``best_t``, else inf, and the
    triangle ids (entries that are not triangles, ``is_tri`` False, read triangle 0 and
    get inf). ``is_tri`` None: every entry is a triangle."""
    if is_tri is not None:
        j = torch.where(is_tri, j, 0)
    t, _, _ = kernels.ray_triangle_rows(o.index_select(0, lr), d.index_select(0, lr), tri_rows, j, watertight)
    # Degenerate triangles have NaN rows in ``tri_rows``, so their t is inf.
    ok = t < best_t.index_select(0, lr)
    if is_tri is not None:
        ok &= is_tri
    return torch.where(ok, t, INF), j


def compiled_leaf_test(dynamic: bool | None = True):
    """:func:`_leaf_test` through torch.compile (``compile: true``): the gathers and the
    ~40 elementwise passes of the triangle test become one kernel; eager if that fails."""
    return compiled_or_eager(_leaf_test, "the BVH triangle test", dynamic)


def _no_hits(N, t_max, dev, dt):
    """Initial traversal state: best t (t_max or inf), triangle -1, barycentrics 0."""
    best_t = torch.full((N,), float("inf"), device=dev, dtype=dt) if t_max is None else t_max.to(dt).clone()
    return best_t, torch.full((N,), -1, device=dev, dtype=torch.int64), torch.zeros(N, 2, device=dev, dtype=dt)


def wavefront_query(tris, wide: WideBVH, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor | None = None,
                    any_hit: bool = False, probe: bool | None = None, dense: bool | None = None, slab=None,
                    leaf=None):
    """Closest (or any) hit of rays o, d (N, 3) through ``wide``, triangles of ``tris``.

    ``tris`` is the :class:`~torchpt.geometry.bvh.TriangleBVH` (its ``triangle_test`` and
    ``tri_rows``, leaf order). Returns (best_t, best_j, best_b) with leaf-order triangle
    ids. ``probe`` (default: on on the CPU, off elsewhere; see the module docstring)
    starts with the depth-first probe. ``dense`` (default: off on the
    CPU, on elsewhere) tests the triangle slots among all hit slots under a mask and
    records winners with a scatter instead of compacting them: two host syncs per step
    fewer, for some wasted triangle tests. ``slab`` replaces :func:`_slab_test`, e.g. by
    :func:`compiled_slab_test` (one fused kernel instead of ~20 passes over (W, pairs)
    tensors; the same hits), and ``leaf`` replaces :func:`_leaf_test`, e.g. by
    :func:`compiled_leaf_test`.
    """
    N = o.shape[0]
    dev, dt = o.device, o.dtype
    best_t, best_j, best_b = _no_hits(N, t_max, dev, dt)
    if N == 0:
        return best_t, best_j, best_b
    W = wide.width
    if dense is None:
        dense = dev.type != "cpu"
    if probe is None:
        probe = dev.type == "cpu"
    box = wide.box_as(dt)
    ref = wide.ref
    Nw = wide.num_nodes
    inv = 1.0 / d
    oT, iT = o.t().contiguous(), inv.t().contiguous()
    # A direction component 0 gives (b - o) * inf = NaN where the origin lies on a slab
    # plane; that slab then counts as "inside" (as in kernels.ray_aabb). Only then is the
    # NaN-scrubbing pass paid for.
    on_plane_possible = bool((d == 0).any())
    scale = 1.0 + 2.0 * 3.0 * torch.finfo(dt).eps  # t_far rounding margin (Ize 2013), as ray_aabb
    # Culling bound: best t for closest hit; for any-hit it drops to 0 once a ray has a hit.
    bound = best_t if not any_hit else best_t.clone()
    slab = slab or _slab_test
    leaf = leaf or _leaf_test

    def leaf_hits(lr, is_tri, j):
        """Test rays ``lr`` against leaf-order triangles ``j``; lower best t, record the winners.

        ``is_tri`` None: every entry is a triangle (compacted on the host: the CPU way);
        else a mask, with the non-triangle entries tested against triangle 0 and ignored
        (no host sync: the GPU way).
        """
        t, j = leaf(tris.tri_rows, o, d, lr, j, is_tri, best_t, tris.watertight)
        best_t.scatter_reduce_(0, lr, t, "amin")
        won = (t < INF) & (t == best_t.index_select(0, lr))  # ties: any one of the equal hits
        if is_tri is None:
            w = _nonzero(won)
            rw = lr.index_select(0, w)
            best_j.index_put_((rw,), j.index_select(0, w))
            if any_hit:
                bound.index_fill_(0, rw, 0.0)
        else:
            jw = torch.full_like(best_j, -1).scatter_reduce_(0, lr, torch.where(won, j, -1), "amax")
            torch.where(jw >= 0, jw, best_j, out=best_j)
            if any_hit:
                bound.masked_fill_(jw >= 0, 0.0)

    def step(pr, pn, nearest):
        """Expand pairs (pr ray, pn node): test child boxes and triangles; return the new pairs."""
        P = pr.numel()
        tn, hit_slot = slab(box, pn, pr, oT, iT, bound, W, scale, on_plane_possible)
        f = _nonzero(hit_slot)  # hit slots, slot-major: f = slot * P + pair
        slot = f // P
        p = f - slot * P
        fr = pr.index_select(0, p)
        fn = pn.index_select(0, p)
        fref = ref.view(-1).index_select(0, slot * Nw + fn)  # only the hit slots' references
        ftn = tn.view(-1).index_select(0, f)
        # -- triangles of the hit triangle slots; lower each ray's best t ------------------
        if dense:
            leaf_hits(fr, fref <= -2, -2 - fref)
        else:
            lt = _nonzero(fref <= -2)
            if lt.numel():
                leaf_hits(fr.index_select(0, lt), None, -2 - fref.index_select(0, lt))
        # -- inner children still nearer than their ray's bound -----------------------------
        keep = (fref >= 0) & (ftn < bound.index_select(0, fr))
        if not nearest:
            i = _nonzero(keep)
            return fr.index_select(0, i), fref.index_select(0, i), None
        # Probe: follow the nearest kept child of each pair, defer the others.
        near = torch.full((P,), INF, device=dev, dtype=dt).scatter_reduce_(0, p, torch.where(keep, ftn, INF), "amin")
        chosen = keep & (ftn == near.index_select(0, p))
        i = _nonzero(chosen)
        dfr = _nonzero(keep & ~chosen)
        later = (fr.index_select(0, dfr), fref.index_select(0, dfr), ftn.index_select(0, dfr))
        return fr.index_select(0, i), fref.index_select(0, i), later

    pr = torch.arange(N, device=dev)
    pn = torch.zeros(N, dtype=torch.int64, device=dev)
    if probe:
        deferred = []
        while pr.numel():
            pr, pn, later = step(pr, pn, True)
            deferred.append(later)
        pr, pn, tn = (torch.cat(x) for x in zip(*deferred))
        i = _nonzero(tn < bound.index_select(0, pr))
        pr, pn = pr.index_select(0, i), pn.index_select(0, i)
    while pr.numel():
        pr, pn, _ = step(pr, pn, False)
    # Barycentrics of each ray's winning triangle (the same test, so they match its t).
    hit = best_j >= 0
    if dense:
        _, b1, b2 = tris.triangle_test(o, d, best_j.clamp_min(0))
        best_b = torch.where(hit[:, None], torch.stack([b1, b2], 1), 0.0)
    else:
        rh = _nonzero(hit)
        if rh.numel():
            _, b1, b2 = tris.triangle_test(o.index_select(0, rh), d.index_select(0, rh), best_j.index_select(0, rh))
            best_b[rh] = torch.stack([b1, b2], 1)
    return best_t, best_j, best_b
