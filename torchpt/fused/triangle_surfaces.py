"""The surface at triangle hits in one pass per row: C on the CPU.

:meth:`SurfaceEvaluator._triangles <torchpt.geometry.surface.SurfaceEvaluator>` eagerly
gathers each hit triangle's corner, edges, face normal, corner normals, corner uvs and
material in separate passes and interpolates in ~20 more; here a row reads its triangle
once and writes position, geometric and shading normal, material and uv. The same
formulas as the torch reference, which stays the path for tangents (normal maps), for
gradients (moving vertices, a differentiable camera) and wherever the library cannot be
built (tests/core/test_fused_diffuse.py checks the surfaces field by field).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch

from torchpt.native import CLibrary, run_row_ranges

# Rows per thread below which the kernel stays on the calling thread.
MIN_ROWS_PER_THREAD = 1 << 14


def _declare(lib: ctypes.CDLL) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.triangle_surface_rows.argtypes = [i64, i64] + [p] * 14
    lib.triangle_surface_rows.restype = ctypes.c_int


_LIBRARY = CLibrary(Path(__file__).with_name("triangle_surfaces_cpu.c"), "triangle_surfaces",
                    "the triangle surfaces' C kernel", "the CPU evaluates triangle hits in torch instead, more slowly",
                    _declare)


def available() -> bool:
    """Whether the C kernel runs here (built on the first call; else one warning)."""
    return _LIBRARY.available()


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return _LIBRARY.unavailable_reason()


class TriangleSurfaces:
    """The kernel over one scene's world-space triangles: their tables, laid out once.
    Call it as ``SurfaceEvaluator._triangles`` (tri (N,) int64, bary (N, 2))."""

    def __init__(self, v0, e1, e2, ng, normals, uvs, material) -> None:
        f32 = torch.float32
        self.tables = tuple(t.detach().to(f32).contiguous() for t in (v0, e1, e2, ng))
        self.normals = None if normals is None else normals.detach().to(f32).contiguous()
        self.uvs = None if uvs is None else uvs.detach().to(f32).contiguous()
        self.material = material.to(torch.int64).contiguous()

    @staticmethod
    def takes(device: torch.device, dtype: torch.dtype) -> bool:
        """The CPU in float32, where the library builds."""
        return device.type == "cpu" and dtype == torch.float32 and available()

    def __call__(self, tri: torch.Tensor, bary: torch.Tensor):
        """(position, geo normal, shading normal, material, uv, tangent None) at the hits."""
        n = tri.shape[0]
        p, ng, ns = (torch.empty(n, 3) for _ in range(3))
        mat, uv = torch.empty(n, dtype=torch.int64), torch.empty(n, 2)
        if n:
            tri, bary = tri.contiguous(), bary.detach().to(torch.float32).contiguous()
            ptrs = [tri.data_ptr(), bary.data_ptr(), *(t.data_ptr() for t in self.tables),
                    None if self.normals is None else self.normals.data_ptr(),
                    None if self.uvs is None else self.uvs.data_ptr(), self.material.data_ptr(),
                    p.data_ptr(), ng.data_ptr(), ns.data_ptr(), mat.data_ptr(), uv.data_ptr()]
            lib = _LIBRARY.lib()
            run_row_ranges(lambda r0, r1: lib.triangle_surface_rows(r0, r1, *ptrs), n, MIN_ROWS_PER_THREAD)
        return p, ng, ns, mat, uv, None
