"""Analytic spheres against rays: the brute-force test every intersector shares.

A sphere is the unit-diameter sphere at the origin under an affine map; a ray is mapped
into each sphere's object space and tested there (scenes hold few spheres). On the CPU
the tests run in C (``spheres_cpu.c``, :class:`torchpt.native.CLibrary`): a ray against
every sphere in registers; elsewhere, and where no C compiler works, in torch.
"""

from __future__ import annotations

import ctypes
import functools
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from torchpt.compiling import compiled_or_eager
from torchpt.geometry import kernels
from torchpt.native import CLibrary, run_row_ranges
from torchpt.rays import HitBatch
from torchpt.vector import matvec

if TYPE_CHECKING:
    from torchpt.scene import Scene


def to_objects(A, v, spelled: bool):
    """A (S, 3, 3) applied to v (n, 3): (n, S, 3). ``spelled`` writes the products out
    per component, elementwise work that torch.compile fuses with the sphere test (a
    matmul there stays a separate cuBLAS call per query); eagerly one (n, 3) × (3, 3S)
    matmul is faster (1.6–1.8× an einsum's batched one on the CPU for 2–4 spheres)."""
    if not spelled:
        return (v @ A.reshape(-1, 3).T).view(v.shape[0], A.shape[0], 3)
    return matvec(A[None], v[:, None])


#: Up to this many spheres the compiled test is unrolled, one sphere after another.
#: Over a symbolic sphere count (compile's dynamic shapes) the nearest-of-S step is a
#: reduction kernel that costs about ten times the elementwise work around it (for one
#: sphere on a GPU, a sixth of a Cornell batch's kernel time).
UNROLL_SPHERES = 16


def _sphere_t(A, b, o, d, s: int):
    """t (n,) of rays o, d (n, 3) against sphere s alone, elementwise (see below)."""
    return kernels.ray_unit_sphere(matvec(A[s], o) + b[s], matvec(A[s], d))


def spheres_closest(A, b, o, d, spelled: bool = False, unroll: int = UNROLL_SPHERES):
    """Rays o, d (n, 3) against the spheres x = A^-1 (u - b), |u| = 0.5 (A (S, 3, 3), b (S, 3)):
    (t (n,), sphere index (n,) or -1). ``spelled`` (compiled): elementwise only, and
    with at most ``unroll`` spheres one sphere at a time (ties go to the lower index)."""
    if spelled and A.shape[0] <= unroll:
        best = torch.full_like(o[:, 0], float("inf"))
        arg = torch.full_like(o[:, 0], -1, dtype=torch.int64)
        for s in range(A.shape[0]):
            t = _sphere_t(A, b, o, d, s)
            arg = torch.where(t < best, s, arg)
            best = torch.minimum(best, t)
        return best, arg
    o_obj = to_objects(A, o, spelled) + b
    d_obj = to_objects(A, d, spelled)
    t = kernels.ray_unit_sphere(o_obj, d_obj)  # (n, S)
    tmin, arg = t.min(dim=1)
    return tmin, torch.where(torch.isfinite(tmin), arg, torch.full_like(arg, -1))


def spheres_occluded(A, b, o, d, t_max, spelled: bool = False, unroll: int = UNROLL_SPHERES):
    """(n,) bool: some sphere (as in :func:`spheres_closest`) lies within (0, t_max (n,))
    of the rays. Shadow rays need no index: one comparison per sphere, no nearest."""
    if spelled and A.shape[0] <= unroll:
        hit = torch.zeros_like(o[:, 0], dtype=torch.bool)
        for s in range(A.shape[0]):
            hit = hit | (_sphere_t(A, b, o, d, s) < t_max)
        return hit
    return spheres_closest(A, b, o, d, spelled, unroll)[0] < t_max


def _declare(lib: ctypes.CDLL) -> None:
    i64, p = ctypes.c_int64, ctypes.c_void_p
    for suffix in ("f32", "f64"):
        closest, occluded = getattr(lib, f"spheres_closest_{suffix}"), getattr(lib, f"spheres_occluded_{suffix}")
        closest.argtypes = [i64, i64, p, p, ctypes.c_int, p, p, p, p]
        occluded.argtypes = [i64, i64, p, p, p, ctypes.c_int, p, p, p]
        closest.restype = occluded.restype = ctypes.c_int


_LIBRARY = CLibrary(Path(__file__).with_name("spheres_cpu.c"), "spheres", "the sphere tests' C kernel library",
                    "the CPU tests spheres in torch instead, more slowly", _declare)
_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}
# Rays per thread below which a test stays on the calling thread (a hand-off costs tens
# of microseconds, about what this many rays take).
MIN_RAYS_PER_THREAD = 1 << 14


def available() -> bool:
    """Whether the C sphere tests run here (built on the first call; else one warning)."""
    return _LIBRARY.available()


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return _LIBRARY.unavailable_reason()


class SphereSet:
    """The analytic spheres of a scene, tested against every ray (scenes hold few).

    Shared by all intersectors: the accelerators cover triangles only and merge this
    result in, so sphere hits are identical whichever accelerator runs.
    """

    def __init__(self, to_object: torch.Tensor, pair_budget: int = 1 << 23) -> None:
        self.A, self.b = to_object[:, :, :3], to_object[:, :, 3]  # (S, 3, 3), (S, 3)
        self.pair_budget = int(pair_budget)
        self.compiled = False  # the tests through torch.compile (:meth:`compile`)

    @classmethod
    def from_scene(cls, scene: Scene, pair_budget: int = 1 << 23) -> "SphereSet | None":
        sph = scene.spheres
        return cls(sph.to_object, pair_budget) if sph is not None and len(sph) > 0 else None

    _test = staticmethod(spheres_closest)
    _occluded = staticmethod(spheres_occluded)

    def compile(self, dynamic: bool | None = True) -> None:
        """``compile: true``: run the tests through torch.compile (one kernel each;
        ``dynamic`` as ``TracerOptions.compile_dynamic``)."""
        self._test = compiled_or_eager(functools.partial(spheres_closest, spelled=True), "the sphere test", dynamic)
        self._occluded = compiled_or_eager(functools.partial(spheres_occluded, spelled=True),
                                           "the sphere shadow test", dynamic)
        self.compiled = True

    def _in_c(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor | None = None):
        """The C test where it takes the rays (CPU, float32/64, nothing needing a gradient),
        else None: (t, sphere index) of :meth:`closest`, or with ``t_max`` the hits of
        :meth:`occluded`."""
        if o.device.type != "cpu" or o.dtype not in _SUFFIX or self.A.device.type != "cpu":
            return None
        if torch.is_grad_enabled() and (self.A.requires_grad or self.b.requires_grad or o.requires_grad):
            return None
        lib = _LIBRARY.lib()
        if lib is None:
            _LIBRARY.available()  # warns once, with the reason
            return None
        A, b = (x.detach().to(o.dtype).contiguous() for x in (self.A, self.b))  # (S, 3, 3), (S, 3): a few floats
        o, d = o.contiguous(), d.to(o.dtype).contiguous()
        n, S = o.shape[0], A.shape[0]
        if t_max is None:
            out = (torch.empty(n, dtype=o.dtype), torch.empty(n, dtype=torch.int64))
            fn = getattr(lib, f"spheres_closest_{_SUFFIX[o.dtype]}")
            args = (o.data_ptr(), d.data_ptr(), S, A.data_ptr(), b.data_ptr(), out[0].data_ptr(), out[1].data_ptr())
        else:
            t_max, out = t_max.to(o.dtype).contiguous(), torch.empty(n, dtype=torch.bool)
            fn = getattr(lib, f"spheres_occluded_{_SUFFIX[o.dtype]}")
            args = (o.data_ptr(), d.data_ptr(), t_max.data_ptr(), S, A.data_ptr(), b.data_ptr(), out.data_ptr())
        run_row_ranges(lambda r0, r1: fn(r0, r1, *args), n, MIN_RAYS_PER_THREAD)
        return out

    def _chunks(self, n: int):
        step = max(1, self.pair_budget // self.A.shape[0])
        return [slice(i, i + step) for i in range(0, n, step)] if n > step else None

    def closest(self, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rays (N, 3) -> (t (N,), local sphere index (N,) int64, -1 on a miss)."""
        c = self._in_c(o, d)
        if c is not None:
            return c
        chunks = self._chunks(o.shape[0])
        if chunks is None:
            return self._test(self.A, self.b, o, d)
        ts, ids = zip(*(self._test(self.A, self.b, o[c], d[c]) for c in chunks))
        return torch.cat(ts), torch.cat(ids)

    def occluded(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """Rays (N, 3), t_max (N,) -> (N,) bool: a sphere lies strictly before t_max."""
        c = self._in_c(o, d, t_max)
        if c is not None:
            return c
        chunks = self._chunks(o.shape[0])
        if chunks is None:
            return self._occluded(self.A, self.b, o, d, t_max)
        return torch.cat([self._occluded(self.A, self.b, o[c], d[c], t_max[c]) for c in chunks])

    def merge_closest(self, best: HitBatch, o: torch.Tensor, d: torch.Tensor, num_triangles: int) -> HitBatch:
        """``best`` with each ray's hit replaced by a strictly nearer sphere hit (ids offset by T)."""
        t_s, idx_s = self.closest(o, d)
        closer = t_s < best.t
        return HitBatch(t=torch.where(closer, t_s, best.t),
                        prim=torch.where(closer, idx_s + num_triangles, best.prim),
                        bary=torch.where(closer[:, None], 0.0, best.bary))
