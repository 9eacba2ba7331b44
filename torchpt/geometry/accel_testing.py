"""Meshes, ray sets and hit comparisons shared by the accelerator tests, checks and benchmarks.

Kept in the package (not under ``tests/``) so the CUDA check and the accelerator
benchmark use exactly the rays and tolerances the tests use. The tolerances of the
float32 checks come from the error bound of the triangle test (:func:`float32_hit_bounds`),
not from a fixed relative error.
"""

from __future__ import annotations

import math

import torch

from torchpt.geometry.transforms import trs
from torchpt.rays import HitBatch
from torchpt.scene import Scene
from torchpt.scene_builder import SceneBuilder


def mesh_grid_scene(vertices, faces, copies: int, instancing: bool, device="cpu", dtype=torch.float32) -> Scene:
    """``copies`` of a mesh (vertices (V, 3), faces (F, 3)) on a grid, each rotated and
    stretched differently: stored once and instanced, or (``instancing=False``) flattened."""
    b = SceneBuilder("grid", instancing=instancing)
    mat = b.add_material("diffuse", color=0.5)
    vertices = torch.as_tensor(vertices, dtype=torch.float64)
    size = float((vertices.amax(0) - vertices.amin(0)).max())
    cols = math.ceil(math.sqrt(copies))
    for k in range(copies):
        m = trs((1.1 * size * (k % cols), 0, 1.1 * size * (k // cols)), (0, 37 * k, 0), (1, 1 + 0.05 * k, 1))
        b.add_mesh(vertices, torch.as_tensor(faces, dtype=torch.int64), m, mat, name=f"copy{k}", instance_key="mesh")
    return b.build().to(device, dtype)


def mesh_scene(vertices, faces, device="cpu", dtype=torch.float32, name="mesh") -> Scene:
    """A scene holding one diffuse mesh: vertices (V, 3), faces (F, 3)."""
    b = SceneBuilder(name)
    mat = b.add_material("diffuse", color=0.5)
    b.add_mesh(torch.as_tensor(vertices, dtype=torch.float64), torch.as_tensor(faces, dtype=torch.int64), None,
               mat, name=name)
    return b.build().to(device, dtype)


def load_mesh_scene(path, device="cpu", dtype=torch.float32) -> Scene:
    """A mesh file (anything trimesh reads: .obj, .ply) as a one-mesh scene."""
    import numpy as np
    import trimesh
    m = trimesh.load(str(path), force="mesh", process=False)
    return mesh_scene(np.asarray(m.vertices), np.asarray(m.faces), device, dtype, name=str(path))


def soup(n=300, seed=1):
    """Random triangles of mixed sizes in the unit cube (overlapping, intersecting)."""
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(n, 1, 3, generator=g, dtype=torch.float64)
    size = 0.02 + 0.2 * torch.rand(n, 1, 1, generator=g, dtype=torch.float64) ** 2
    v = c + size * torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
    return v.reshape(-1, 3), torch.arange(3 * n).reshape(n, 3)


def flat_grid(n=8):
    """An n x n grid of squares in the plane z = 0: every node box has zero z extent."""
    xs = torch.linspace(0, 1, n + 1, dtype=torch.float64)
    X, Y = torch.meshgrid(xs, xs, indexing="ij")
    v = torch.stack([X.reshape(-1), Y.reshape(-1), torch.zeros((n + 1) ** 2, dtype=torch.float64)], 1)
    i = torch.arange(n)
    a = (i[:, None] * (n + 1) + i[None, :]).reshape(-1)
    f = torch.cat([torch.stack([a, a + n + 1, a + n + 2], 1), torch.stack([a, a + n + 2, a + 1], 1)])
    return v, f


def scene_bounds(scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    v = scene.triangles.vertices.reshape(-1, 3)
    return v.amin(0), v.amax(0)


def random_rays(lo: torch.Tensor, hi: torch.Tensor, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Incoherent rays: origins uniform in the box [lo, hi] (3,), directions uniform on the sphere."""
    g = torch.Generator().manual_seed(seed)
    o = lo.cpu() + (hi - lo).cpu() * torch.rand(n, 3, generator=g, dtype=lo.dtype)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=lo.dtype), dim=1)
    return o.to(lo.device), d.to(lo.device)


def camera_rays(lo: torch.Tensor, hi: torch.Tensor, width: int, height: int | None = None,
                view=(0.3, 0.2, 1.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole rays through pixel centres, framed so the box [lo, hi] fills the view.

    The eye looks at the box centre from direction ``view``, at the distance where the
    box's bounding sphere just fits a 40 degree field of view.
    """
    height = height or width
    dev, dt = lo.device, lo.dtype
    c = 0.5 * (lo + hi)
    r = 0.5 * float((hi - lo).norm())
    fov = math.radians(40.0)
    w = torch.nn.functional.normalize(torch.tensor(view, dtype=dt, device=dev), dim=0)
    eye = c + w * (r / math.sin(fov / 2)) * 0.8  # a little closer: the mesh fills the frame
    fwd = -w
    up0 = torch.tensor([0.0, 1.0, 0.0], dtype=dt, device=dev)
    right = torch.nn.functional.normalize(torch.linalg.cross(fwd, up0), dim=0)
    up = torch.linalg.cross(right, fwd)
    tan = math.tan(fov / 2)
    ys = (1 - 2 * (torch.arange(height, device=dev, dtype=dt) + 0.5) / height) * tan
    xs = (2 * (torch.arange(width, device=dev, dtype=dt) + 0.5) / width - 1) * tan * width / height
    d = fwd + xs[None, :, None] * right + ys[:, None, None] * up
    d = torch.nn.functional.normalize(d.reshape(-1, 3), dim=1)
    return eye.expand_as(d).contiguous(), d


def compare_hits(ref: HitBatch, got: HitBatch, rtol: float = 1e-5) -> dict:
    """How ``got`` differs from ``ref``: mask mismatches, worst relative t error, id differences.

    An id difference counts only where the two t's differ (an exact tie between two
    triangles may legitimately pick either). Returns a dict; ``ok`` says all is within
    ``rtol``.
    """
    mask_diff = int((ref.hit != got.hit).sum())
    both = ref.hit & got.hit
    rel = ((ref.t - got.t).abs() / ref.t.abs().clamp_min(1e-30))[both]
    worst = float(rel.max()) if rel.numel() else 0.0
    id_diff = int(((ref.prim != got.prim) & both).sum())
    id_diff_not_tie = int(((ref.prim != got.prim) & both & (rel_full(ref, got) > rtol)).sum())
    finite = bool(torch.isfinite(got.bary).all()) and not bool(torch.isnan(got.t).any())
    return {"mask_diff": mask_diff, "t_rel": worst, "id_diff": id_diff, "id_diff_not_tie": id_diff_not_tie,
            "finite": finite, "hits": int(ref.hit.sum()), "n": int(ref.t.shape[0]),
            "ok": mask_diff == 0 and worst <= rtol and id_diff_not_tie == 0 and finite}


def check_any_hit(acc, brute, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor) -> None:
    """Raise ``AssertionError`` unless ``acc.any_hit`` agrees with ``acc.closest_hit`` and ``brute``.

    With t_max = inf it is the closest hit's mask; it is strict (nothing at t_max just
    below the closest hit, something just above it); for ``t_max`` it equals the
    brute-force intersector's answer.
    """
    h = acc.closest_hit(o, d)
    inf = torch.full_like(h.t, float("inf"))
    assert torch.equal(acc.any_hit(o, d, inf), h.hit)
    assert not bool(acc.any_hit(o, d, torch.where(h.hit, h.t * (1 - 1e-4), inf))[h.hit].any())
    assert bool(acc.any_hit(o, d, h.t * (1 + 1e-4))[h.hit].all())
    assert torch.equal(acc.any_hit(o, d, t_max), brute.any_hit(o, d, t_max))


def rel_full(ref: HitBatch, got: HitBatch) -> torch.Tensor:
    return (ref.t - got.t).abs() / ref.t.abs().clamp_min(1e-30)


# -- float32 error bounds of the Moller-Trumbore test ------------------------------------------
#: float32's unit roundoff.
U32 = 2.0 ** -24


def _gamma(n: int) -> float:
    """Higham's gamma_n = n u / (1 - n u): the bound on n float32 roundings compounded."""
    return n * U32 / (1 - n * U32)


def float32_hit_bounds(o: torch.Tensor, d: torch.Tensor, corners: torch.Tensor) -> dict[str, torch.Tensor]:
    """Exact (float64) Moller-Trumbore answers of float32 rays o, d (N, 3) against float32
    triangles ``corners`` (N, 3, 3), and how far any float32 evaluation of the test may
    stray from them: ``t``, ``b0``, ``b1``, ``b2`` and ``t_err``, ``b0_err``, ``b1_err``,
    ``b2_err``, each (N,), float64.

    The test computes p = d x e2, det = e1.p, s = o - v0, q = s x e1, b1 = s.p / det,
    b2 = d.q / det, t = e2.q / det from e1 = v1 - v0, e2 = v2 - v0 (the same float32
    subtractions in every implementation). In the standard model of float arithmetic,
    with or without fused multiply-adds, a 2-term cross-product component errs by at
    most gamma_2 times the sum of its terms' magnitudes, s by u|s|, and a 3-term dot of
    such components by gamma_3 more (Higham, *Accuracy and Stability of Numerical
    Algorithms*, 3.1). With the magnitude vectors P_i = |d_j||e2_k| + |d_k||e2_j| and
    Q_i = |s_j||e1_k| + |s_k||e1_j|, a numerator x.y errs by at most gamma_6 sum |x_i| Y_i,
    det by gamma_6 D with D = sum |e1_i| P_i, and the quotient (a reciprocal and a
    product) by two more roundings:

        t_err = gamma_7 (sum |e2_i| Q_i + |t| D) / |det| + gamma_3 |t|

    and likewise b1 (sum |s_i| P_i), b2 (sum |d_i| Q_i); b0 = 1 - b1 - b2 errs by at
    most the sum of theirs. Two float32 evaluations (say torch's and Triton's with its
    FMAs) may differ by twice these. Rays nearly parallel to the plane have a large
    |t| D / |det|: their t is ill-conditioned, and the bound says by how much.
    """
    o64, d64 = o.double(), d.double()
    v = corners.float()
    e1, e2 = (v[:, 1] - v[:, 0]).double(), (v[:, 2] - v[:, 0]).double()
    v0 = v[:, 0].double()
    s = o64 - v0
    p = torch.linalg.cross(d64, e2)
    q = torch.linalg.cross(s, e1)
    det = (e1 * p).sum(-1)
    inv = 1.0 / torch.where(det == 0, 1.0, det)
    t, b1, b2 = (e2 * q).sum(-1) * inv, (s * p).sum(-1) * inv, (d64 * q).sum(-1) * inv

    def mags(a, b):  # |a| x |b| per component, without cancellation
        a, b = a.abs(), b.abs()
        return torch.stack([a[:, 1] * b[:, 2] + a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] + a[:, 0] * b[:, 2],
                            a[:, 0] * b[:, 1] + a[:, 1] * b[:, 0]], -1)

    P, Q = mags(d64, e2), mags(s, e1)
    D = (e1.abs() * P).sum(-1)
    adet = det.abs().clamp_min(1e-300)

    def err(num_mag, value):
        return _gamma(7) * (num_mag + value.abs() * D) / adet + _gamma(3) * value.abs()

    t_err = err((e2.abs() * Q).sum(-1), t)
    b1_err, b2_err = err((s.abs() * P).sum(-1), b1), err((d64.abs() * Q).sum(-1), b2)
    return {"t": t, "b0": 1 - b1 - b2, "b1": b1, "b2": b2, "t_err": t_err, "b0_err": b1_err + b2_err,
            "b1_err": b1_err, "b2_err": b2_err}


def _grazing(b: dict[str, torch.Tensor]) -> torch.Tensor:
    """Where float32 rounding may decide hit or miss: a barycentric or t within its bound of 0."""
    return ((b["b0"].abs() <= b["b0_err"]) | (b["b1"].abs() <= b["b1_err"]) | (b["b2"].abs() <= b["b2_err"])
            | (b["t"].abs() <= b["t_err"]))


def _hit_inside(b: dict[str, torch.Tensor]) -> torch.Tensor:
    """Where some float32 evaluation may report a hit: every barycentric and t no further
    than its bound below 0 (nothing else can be a hit of a correct float32 test)."""
    return ((b["b0"] >= -b["b0_err"]) & (b["b1"] >= -b["b1_err"]) & (b["b2"] >= -b["b2_err"])
            & (b["t"] >= -b["t_err"]))


def compare_float32_hits(ref: HitBatch, got: HitBatch, o: torch.Tensor, d: torch.Tensor,
                         vertices: torch.Tensor) -> dict:
    """Two float32 closest-hit answers for rays o, d (N, 3) against the triangles
    ``vertices`` (T, 3, 3), judged against the exact answers and their float32 error
    bounds (:func:`float32_hit_bounds`).

    Every reported hit must be a possible hit of its triangle, with t within its bound
    of the exact t (``t_out_of_bound``: how many are not; ``t_ratio``: the worst
    |t - exact| / bound). A ray on which the two disagree is explained only as

    - a *tie*: both triangles are possible hits and their exact t lie within the sum of
      their bounds, so rounding may order them either way; or
    - a *graze*: the nearer answer's hit lies within rounding of its triangle's edge (or
      of t = 0), where a float32 test may hit or miss (Moller-Trumbore is not
      watertight: the ray may slip through, or hit, the edge).

    ``ok``: finite answers, every t within bound, and no unexplained difference.
    """
    n = int(ref.t.shape[0])
    T = int(vertices.shape[0])

    def bounds(prim):
        return float32_hit_bounds(o, d, vertices[prim.clamp(0, T - 1)])

    b_ref, b_got = bounds(ref.prim), bounds(got.prim)
    out_of_bound, ratio = 0, 0.0
    for h, b in ((ref, b_ref), (got, b_got)):
        m = h.hit
        dev = (h.t.double() - b["t"]).abs()
        out_of_bound += int((m & ((dev > b["t_err"]) | ~_hit_inside(b))).sum())
        if bool(m.any()):
            ratio = max(ratio, float((dev / b["t_err"].clamp_min(1e-300))[m].max()))
    both = ref.hit & got.hit
    id_diff = both & (ref.prim != got.prim)
    tie = id_diff & _hit_inside(b_ref) & _hit_inside(b_got) & (
        (b_ref["t"] - b_got["t"]).abs() <= b_ref["t_err"] + b_got["t_err"])
    nearer_ref = ref.t <= got.t
    graze_pair = id_diff & torch.where(nearer_ref, _grazing(b_ref), _grazing(b_got))
    mask_diff = ref.hit != got.hit
    graze_mask = mask_diff & torch.where(ref.hit, _grazing(b_ref), _grazing(b_got))
    finite = bool(torch.isfinite(got.bary).all()) and not bool(torch.isnan(got.t).any())
    out = {"n": n, "hits": int(ref.hit.sum()), "mask_diff": int(mask_diff.sum()), "id_diff": int(id_diff.sum()),
           "ties": int(tie.sum()), "grazes": int((graze_pair & ~tie).sum() + graze_mask.sum()),
           "unexplained": int((id_diff & ~tie & ~graze_pair).sum() + (mask_diff & ~graze_mask).sum()),
           "t_out_of_bound": out_of_bound, "t_ratio": ratio, "finite": finite}
    out["ok"] = finite and out["unexplained"] == 0 and out_of_bound == 0
    return out


def compare_float32_any_hits(ref: torch.Tensor, got: torch.Tensor, closest_ref: HitBatch, closest_got: HitBatch,
                             o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor, vertices: torch.Tensor) -> dict:
    """Two float32 any-hit answers (N,) bool for rays o, d within ``t_max`` (N,), given
    both implementations' closest hits. Where they disagree, rounding must explain it:
    the two closest hits differ on that ray (judged by :func:`compare_float32_hits`), or
    a closest hit lies within its float32 bound of ``t_max``. ``ok``: none unexplained."""
    T = int(vertices.shape[0])
    near = torch.zeros_like(ref)
    for h in (closest_ref, closest_got):
        b = float32_hit_bounds(o, d, vertices[h.prim.clamp(0, T - 1)])
        near |= h.hit & ((h.t.double() - t_max.double()).abs() <= 2 * b["t_err"])
    closest_differ = (closest_ref.hit != closest_got.hit) | (closest_ref.prim != closest_got.prim)
    diff = ref != got
    unexplained = int((diff & ~near & ~closest_differ).sum())
    return {"n": int(ref.shape[0]), "blocked": int(ref.sum()), "differ": int(diff.sum()), "unexplained": unexplained,
            "ok": unexplained == 0}
