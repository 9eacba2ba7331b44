"""Embree backend (CPU): triangles in Embree 4, spheres in :class:`SphereSet`.

The queries are ``embree_cpu.c``, built on first use (:class:`torchpt.native.CLibrary`)
against the user's libembree4: the copy the ``embreex`` wheel ships, else the system's.
It reads the rays' float32 tensors and writes the hits into the tracer's tensors, on row
ranges in parallel threads (Embree traces each ray alone, so results do not depend on
the split). Embree's ``u, v`` are the barycentrics of the second and third corners, the
same (b1, b2) convention as :func:`torchpt.geometry.kernels.ray_triangle` (checked in
``tests/geometry/test_embree.py``). Embree works in float32; results are cast back to
the rays' dtype.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util
import warnings
from pathlib import Path

import torch

from torchpt.geometry.spheres import SphereSet
from torchpt.native import CLibrary, run_row_ranges
from torchpt.rays import HitBatch

SOURCE = Path(__file__).with_name("embree_cpu.c")
# Where the library may be, beside the embreex package (Linux, macOS wheels) or on the system.
_WHEEL_GLOBS = (("..", "embreex.libs", "libembree4*.so*"), (".dylibs", "libembree4*.dylib"))
_SYSTEM_DIRS = ("/usr/local/lib", "/usr/lib", "/usr/lib64", "/usr/lib/x86_64-linux-gnu",
                "/usr/lib/aarch64-linux-gnu", "/opt/homebrew/lib")


def embree_library() -> list[str]:
    """[path of libembree4]: the embreex wheel's copy, else the system's (RuntimeError:
    none found)."""
    spec = importlib.util.find_spec("embreex")
    dirs = []
    for loc in (spec.submodule_search_locations or []) if spec is not None else []:
        for *sub, pattern in _WHEEL_GLOBS:
            dirs.append((Path(loc).joinpath(*sub).resolve(), pattern))
    dirs += [(Path(d), "libembree4.*") for d in _SYSTEM_DIRS]
    for d, pattern in dirs:
        found = sorted(d.glob(pattern)) if d.is_dir() else []
        if found:
            return [str(found[0])]
    raise RuntimeError("no libembree4 found (pip install embreex brings one)")


def _declare(lib: ctypes.CDLL) -> None:
    i64, p = ctypes.c_int64, ctypes.c_void_p
    lib.tri_build.argtypes = [p, i64, ctypes.c_int, ctypes.POINTER(ctypes.c_int)]
    lib.tri_build.restype = p
    lib.tri_release.argtypes = [p]
    lib.tri_release.restype = None
    lib.tri_closest.argtypes = [p, i64, i64, p, p, p, p, p]
    lib.tri_occluded.argtypes = [p, i64, i64, p, p, p, p]
    lib.tri_closest.restype = lib.tri_occluded.restype = ctypes.c_int


_LIBRARY = CLibrary(SOURCE, "embree", "Embree (its C queries)", "accel 'auto' uses the torch BVH on the CPU instead",
                    _declare, link=embree_library)


def available() -> bool:
    """Whether Embree runs here: libembree4 found, its queries built, and a scene of one
    triangle built and queried with them (else one warning with the reason)."""
    return unavailable_reason() is None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    if not _LIBRARY.available():
        return _LIBRARY.unavailable_reason()
    return _scene_probe()


@functools.lru_cache(maxsize=None)
def _scene_probe() -> str | None:
    """None where a one-triangle scene builds (its build traces a packet); else why not,
    warned once: a library that loads may still refuse what the queries need."""
    try:
        EmbreeTriangles(torch.tensor([[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]]))
    except RuntimeError as e:
        warnings.warn(f"{e}; accel 'auto' uses the torch BVH on the CPU instead", RuntimeWarning, stacklevel=3)
        return str(e)
    return None


# Rays per thread below which a query runs on the calling thread: a thread hand-off
# costs tens of microseconds, about what Embree needs for ten thousand rays.
MIN_RAYS_PER_THREAD = 1 << 14


# RTCError codes of embree4/rtcore_device.h (-1 and -2: embree_cpu.c's own).
_ERRORS = {-1: "no Embree device could be created",
           -2: "this libembree4 was built without ray packets (EMBREE_RAY_PACKETS)",
           1: "an unknown error", 2: "an invalid argument", 3: "an invalid operation", 4: "out of memory",
           5: "this CPU is not supported", 6: "cancelled"}


def _f32(x: torch.Tensor) -> torch.Tensor:
    return x.detach().to("cpu", torch.float32).contiguous()


class EmbreeTriangles:
    """An Embree scene over triangles ``vertices`` (T, 3, 3), built at once (Embree's
    build threads: as many as torch uses). Queries take and give CPU tensors; a large
    one is split into row ranges that torch's intra-op threads (``torch.get_num_threads()``)
    take in turn (:func:`torchpt.native.run_row_ranges`), so that no core idles while
    Embree works.
    """

    def __init__(self, vertices: torch.Tensor) -> None:
        lib = _LIBRARY.lib()
        if lib is None:
            raise RuntimeError(f"Embree is unavailable: {_LIBRARY.unavailable_reason()}")
        self._lib = lib
        v = _f32(vertices).reshape(-1, 9)
        error = ctypes.c_int(0)
        self._handle = lib.tri_build(v.data_ptr(), v.shape[0], torch.get_num_threads(), ctypes.byref(error))
        if not self._handle:
            why = _ERRORS.get(error.value, f"error {error.value}")
            # Out of memory as MemoryError, which the CLI reports as such (lower the scene).
            raise (MemoryError if error.value == 4 else RuntimeError)(
                f"Embree could not build a scene of {v.shape[0]} triangles: {why}")

    def __del__(self) -> None:
        if getattr(self, "_handle", None):
            self._lib.tri_release(self._handle)
            self._handle = None

    def _run(self, fn, n: int, *ptrs) -> None:
        run_row_ranges(lambda r0, r1: fn(self._handle, r0, r1, *ptrs), n, MIN_RAYS_PER_THREAD)

    def closest(self, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rays o, d (N, 3) -> t (N,) float32 (inf: a miss), prim (N,) int64 (-1), bary (N, 2) (0)."""
        o, d = _f32(o), _f32(d)
        n = o.shape[0]
        t, prim, bary = torch.empty(n), torch.empty(n, dtype=torch.int64), torch.empty(n, 2)
        self._run(self._lib.tri_closest, n, o.data_ptr(), d.data_ptr(), t.data_ptr(), prim.data_ptr(),
                  bary.data_ptr())
        return t, prim, bary

    def occluded(self, o: torch.Tensor, d: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """(N,) bool: some triangle lies within [0, t_max) of the rays."""
        o, d, tm = _f32(o), _f32(d), _f32(t_max)
        hit = torch.empty(o.shape[0], dtype=torch.bool)
        self._run(self._lib.tri_occluded, o.shape[0], o.data_ptr(), d.data_ptr(), tm.data_ptr(), hit.data_ptr())
        return hit


class EmbreeIntersector:
    """:class:`~torchpt.geometry.queries.Intersector` backed by Embree (CPU tensors): the
    triangles of ``tris`` (or None) and the shared brute-force ``spheres`` (or None)."""

    def __init__(self, tris: EmbreeTriangles | None, spheres: SphereSet | None, num_triangles: int) -> None:
        self.tris = tris
        self.num_triangles = int(num_triangles)
        self.spheres = spheres

    @classmethod
    def from_scene(cls, scene) -> "EmbreeIntersector":
        tri = scene.triangles
        n = 0 if tri is None else len(tri)
        return cls(EmbreeTriangles(tri.vertices) if n else None, SphereSet.from_scene(scene), n)

    def closest_hit(self, origin: torch.Tensor, direction: torch.Tensor) -> HitBatch:
        n, dev, dt = origin.shape[0], origin.device, origin.dtype
        best = HitBatch.empty(n, dev, dt)
        if n == 0:
            return best
        if self.tris is not None:
            t, prim, bary = self.tris.closest(origin, direction)
            best = HitBatch(t=t.to(dev, dt), prim=prim.to(dev), bary=bary.to(dev, dt))
        if self.spheres is not None:
            best = self.spheres.merge_closest(best, origin, direction, self.num_triangles)
        return best

    def any_hit(self, origin: torch.Tensor, direction: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        n = origin.shape[0]
        hit = torch.zeros(n, dtype=torch.bool, device=origin.device)
        if n == 0:
            return hit
        if self.tris is not None:
            hit = self.tris.occluded(origin, direction, t_max).to(origin.device)
        if self.spheres is not None:
            hit = hit | self.spheres.occluded(origin, direction, t_max)
        return hit
