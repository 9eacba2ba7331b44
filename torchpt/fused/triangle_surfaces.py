"""The surface at triangle hits in one pass per row: Triton on CUDA, C on the CPU.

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

from torchpt import triton_warmup
from torchpt.native import CLibrary, run_row_ranges

try:
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - the torch reference serves
    triton = None

# Rows per thread below which the C kernel stays on the calling thread.
MIN_ROWS_PER_THREAD = 1 << 14
BLOCK = 128
WARPS = 4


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


if triton is not None:
    from torchpt.fused.triton_rows import load3, store3

    @triton.jit(do_not_specialize=["n"])
    def triangle_surface_kernel(tri_ptr, bary_ptr, v0_ptr, e1_ptr, e2_ptr, ng_ptr, nrm_ptr, uv_ptr, mat_ptr,
                                out_p_ptr, out_ng_ptr, out_ns_ptr, out_mat_ptr, out_uv_ptr, n,
                                NORMALS: tl.constexpr, UVS: tl.constexpr, BLOCK: tl.constexpr):
        row = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
        m = row < n
        tri = tl.load(tri_ptr + row, mask=m, other=0)
        b1 = tl.load(bary_ptr + row * 2, mask=m, other=0.0)
        b2 = tl.load(bary_ptr + row * 2 + 1, mask=m, other=0.0)
        b0 = 1 - b1 - b2
        vx, vy, vz = load3(v0_ptr, tri * 3, m)
        ax, ay, az = load3(e1_ptr, tri * 3, m)
        cx, cy, cz = load3(e2_ptr, tri * 3, m)
        # From barycentrics, not o + t d: the error then scales with the vertices only.
        px, py, pz = vx + b1 * ax + b2 * cx, vy + b1 * ay + b2 * cy, vz + b1 * az + b2 * cz
        gx, gy, gz = load3(ng_ptr, tri * 3, m)
        sx, sy, sz = gx, gy, gz
        if NORMALS:
            n0x, n0y, n0z = load3(nrm_ptr, tri * 9, m)
            n1x, n1y, n1z = load3(nrm_ptr, tri * 9 + 3, m)
            n2x, n2y, n2z = load3(nrm_ptr, tri * 9 + 6, m)
            lx, ly, lz = b0 * n0x + b1 * n1x + b2 * n2x, b0 * n0y + b1 * n1y + b2 * n2y, b0 * n0z + b1 * n1z + b2 * n2z
            norm = tl.maximum(tl.sqrt_rn(lx * lx + ly * ly + lz * lz), 1e-30)
            lx, ly, lz = lx / norm, ly / norm, lz / norm
            # An interpolated normal pointing into the surface would leak light: fall back.
            inward = (lx * gx + ly * gy + lz * gz) > 0
            sx, sy, sz = tl.where(inward, lx, gx), tl.where(inward, ly, gy), tl.where(inward, lz, gz)
        if UVS:
            u = b0 * tl.load(uv_ptr + tri * 6, mask=m, other=0.0) + b1 * tl.load(uv_ptr + tri * 6 + 2, mask=m, other=0.0) \
                + b2 * tl.load(uv_ptr + tri * 6 + 4, mask=m, other=0.0)
            v = b0 * tl.load(uv_ptr + tri * 6 + 1, mask=m, other=0.0) + b1 * tl.load(uv_ptr + tri * 6 + 3, mask=m, other=0.0) \
                + b2 * tl.load(uv_ptr + tri * 6 + 5, mask=m, other=0.0)
        else:
            u, v = b1, b2
        store3(out_p_ptr, row * 3, m, px, py, pz)
        store3(out_ng_ptr, row * 3, m, gx, gy, gz)
        store3(out_ns_ptr, row * 3, m, sx, sy, sz)
        tl.store(out_mat_ptr + row, tl.load(mat_ptr + tri, mask=m, other=0), mask=m)
        tl.store(out_uv_ptr + row * 2, u, mask=m)
        tl.store(out_uv_ptr + row * 2 + 1, v, mask=m)


class TriangleSurfaces:
    """The kernel over one scene's world-space triangles: their tables, laid out once.
    Call it as ``SurfaceEvaluator._triangles`` (tri (N,) int64, bary (N, 2))."""

    def __init__(self, v0, e1, e2, ng, normals, uvs, material, backend: str = "c") -> None:
        f32 = torch.float32
        self.backend = backend
        self.tables = tuple(t.detach().to(f32).contiguous() for t in (v0, e1, e2, ng))
        self.normals = None if normals is None else normals.detach().to(f32).contiguous()
        self.uvs = None if uvs is None else uvs.detach().to(f32).contiguous()
        self.material = material.to(torch.int64).contiguous()
        self._compiling = None
        if backend == "triton":
            i64 = torch.int64
            flags = dict(NORMALS=self.normals is not None, UVS=self.uvs is not None)
            args = (i64, f32, f32, f32, f32, f32, f32, f32, i64, f32, f32, f32, i64, f32, 1 << 20)
            self._compiling = triton_warmup.precompile(
                ("triangle-surface", *flags.values()), v0.device,
                lambda: triangle_surface_kernel.warmup(*args, BLOCK=BLOCK, num_warps=WARPS, grid=(1,), **flags))

    @staticmethod
    def takes(device: torch.device, dtype: torch.dtype, interpreter_ok: bool = False) -> str | None:
        """Which kernel serves float32 surfaces on ``device``: ``"triton"`` on CUDA (with
        ``interpreter_ok`` also on the CPU under Triton's interpreter), ``"c"`` on the CPU
        where the library builds; None elsewhere."""
        if dtype != torch.float32:
            return None
        if triton_warmup.launches_on(device, interpreter_ok):
            return "triton"
        return "c" if device.type == "cpu" and available() else None

    def __call__(self, tri: torch.Tensor, bary: torch.Tensor):
        """(position, geo normal, shading normal, material, uv, tangent None) at the hits."""
        n = tri.shape[0]
        dev = bary.device
        p, ng, ns = (torch.empty(n, 3, device=dev) for _ in range(3))
        mat, uv = torch.empty(n, dtype=torch.int64, device=dev), torch.empty(n, 2, device=dev)
        if not n:
            return p, ng, ns, mat, uv, None
        tri, bary = tri.contiguous(), bary.detach().to(torch.float32).contiguous()
        v0 = self.tables[0]
        if self.backend == "triton":
            triton_warmup.wait(self._compiling)
            triangle_surface_kernel[(triton.cdiv(n, BLOCK),)](
                tri, bary, *self.tables, v0 if self.normals is None else self.normals,
                v0 if self.uvs is None else self.uvs, self.material, p, ng, ns, mat, uv, n,
                NORMALS=self.normals is not None, UVS=self.uvs is not None, BLOCK=BLOCK, num_warps=WARPS)
            return p, ng, ns, mat, uv, None
        ptrs = [tri.data_ptr(), bary.data_ptr(), *(t.data_ptr() for t in self.tables),
                None if self.normals is None else self.normals.data_ptr(),
                None if self.uvs is None else self.uvs.data_ptr(), self.material.data_ptr(),
                p.data_ptr(), ng.data_ptr(), ns.data_ptr(), mat.data_ptr(), uv.data_ptr()]
        lib = _LIBRARY.lib()
        run_row_ranges(lambda r0, r1: lib.triangle_surface_rows(r0, r1, *ptrs), n, MIN_ROWS_PER_THREAD)
        return p, ng, ns, mat, uv, None
