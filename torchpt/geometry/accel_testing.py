"""Meshes, ray sets and hit comparisons shared by the accelerator tests, checks and benchmarks.

Kept in the package (not under ``tests/``) so the CUDA check and the accelerator
benchmark use exactly the rays and tolerances the tests use.
"""

from __future__ import annotations

import math

import torch

from torchpt.rays import HitBatch
from torchpt.scene import Scene
from torchpt.scene_builder import SceneBuilder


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
