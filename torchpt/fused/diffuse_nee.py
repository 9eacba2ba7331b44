"""The diffuse bounce with next-event estimation in one kernel: Triton on CUDA, C on the CPU.

:meth:`PathTracer._scatter_rows <torchpt.integrator.PathTracer._scatter_rows>` for the
``diffuse`` kind with light sampling, eagerly, is ~150 whole-batch tensor operations:
the shading frame, cosine sampling, the leak guards, the ray offset, the light choice
and its triangle point, the BSDF's value and density there, the power-heuristic weight
and the shadow ray. Each reads and writes every row. Here each row is done in registers
and written once: the new ray, its weight and density, and its shadow ray (on the CPU
with its usable mask, for the compacted shadow rays there).

The same formulas in the same order as the torch reference (which stays the path for
gradients and for every scene these kernels do not take), so the outputs agree to float
rounding (tests/core/test_fused_diffuse.py). They take the scenes whose lights are
triangles (no environment, sphere lights or emission textures), without textures:
:meth:`DiffuseNEE.takes`; the Triton kernel with masked shadow rays.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import torch

from torchpt import triton_warmup
from torchpt.native import CLibrary, run_row_ranges
from torchpt.rays import offset_constants

try:
    import triton
    import triton.language as tl
except ImportError:  # pragma: no cover - the torch reference serves
    triton = None

BLOCK = 128
WARPS = 4
# Rows per thread below which the C kernel stays on the calling thread.
MIN_ROWS_PER_THREAD = 1 << 13


class _Lights(ctypes.Structure):
    """The C kernel's light tables (diffuse_nee_cpu.c, ``Lights``): pointers and sizes."""
    _fields_ = ([(k, ctypes.c_void_p) for k in ("cdf", "pmf", "pack", "emission", "group_pmf", "plane_n", "plane_off",
                                                 "alias_prob", "face_pmf", "group_prim", "local", "tri_mat", "slot",
                                                 "code_base", "alias_col", "cull_prim")]
                + [(k, ctypes.c_int64) for k in ("groups", "planes", "faces")] + [("culled", ctypes.c_int)])


#: The light tables that hold indices (int64 for the C kernel); the rest are float32.
_INDEX_TABLES = ("group_prim", "local", "tri_mat", "slot", "code_base", "alias_col", "cull_prim")


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, f = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float
    lib.diffuse_nee_rows.argtypes = [i64, i64, p, p, p, p, p, p, p, i64, p, p, p, f, f, f, p, p, p, p, p, p, p, p, p]
    lib.diffuse_nee_rows.restype = ctypes.c_int


_LIBRARY = CLibrary(Path(__file__).with_name("diffuse_nee_cpu.c"), "diffuse_nee", "the fused diffuse bounce's C kernel",
                    "the CPU shades diffuse rows through the torch path instead, more slowly", _declare)


def available() -> bool:
    """Whether the C kernel runs here (built on the first call; else one warning). The
    Triton kernel needs only Triton."""
    return _LIBRARY.available()


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return _LIBRARY.unavailable_reason()


if triton is not None:
    from torchpt.fused.triton_rows import load3, store3

    @triton.jit
    def _offset1(p, n, absolute, near, INT_SCALE: tl.constexpr):
        # rays.offset_origin for float32, one component: integer ulps away from the
        # origin, an absolute step near it.
        of_i = (INT_SCALE * n).to(tl.int32)
        bits = p.to(tl.int32, bitcast=True)
        p_i = tl.where(p < 0, bits - of_i, bits + of_i).to(tl.float32, bitcast=True)
        return tl.where(tl.abs(p) < near, p + absolute * n, p_i)

    @triton.jit(do_not_specialize=["n", "groups", "steps", "planes", "faces", "u_stride"])
    def diffuse_nee_kernel(
            # per row
            dir_ptr, thr_ptr, pos_ptr, nrm_ptr, geo_ptr, mid_ptr, u_ptr, valid_ptr,
            # tables
            color_ptr, cdf_ptr, group_prim_ptr, pmf_ptr, local_ptr, pack_ptr, tri_mat_ptr, emission_ptr,
            # culled groups
            group_pmf_ptr, slot_ptr, plane_n_ptr, plane_off_ptr, code_base_ptr, alias_prob_ptr, alias_col_ptr,
            cull_prim_ptr, face_pmf_ptr,
            # outputs
            out_dir_ptr, out_org_ptr, out_w_ptr, out_pdf_ptr,
            sh_org_ptr, sh_dir_ptr, sh_tmax_ptr, sh_c_ptr,
            n, groups, steps, planes, faces, absolute, near, u_stride,
            CULLED: tl.constexpr, HAS_VALID: tl.constexpr, INT_SCALE: tl.constexpr, BLOCK: tl.constexpr):
        row = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
        m = row < n
        dx, dy, dz = load3(dir_ptr, row * 3, m)
        nx, ny, nz = load3(nrm_ptr, row * 3, m)
        gx, gy, gz = load3(geo_ptr, row * 3, m)
        px, py, pz = load3(pos_ptr, row * 3, m)
        mid = tl.load(mid_ptr + row, mask=m, other=0)
        ar, ag, ab = load3(color_ptr, mid * 3, m)
        u1 = tl.load(u_ptr + row * u_stride + 1, mask=m, other=0.5)
        u2 = tl.load(u_ptr + row * u_stride + 2, mask=m, other=0.5)
        u4 = tl.load(u_ptr + row * u_stride + 4, mask=m, other=0.5)
        u5 = tl.load(u_ptr + row * u_stride + 5, mask=m, other=0.5)
        u6 = tl.load(u_ptr + row * u_stride + 6, mask=m, other=0.5)

        # The shading frame (sampling.orthonormal_frame): rows s, t, n.
        sign = tl.where(nz >= 0, 1.0, -1.0)
        a = -1.0 / (sign + nz)
        b = nx * ny * a
        sx, sy, sz = 1.0 + sign * nx * nx * a, sign * b, -sign * nx
        tx, ty, tz = b, sign + ny * ny * a, -ny
        wwx, wwy, wwz = -dx, -dy, -dz
        # Only wi's normal component is read: the diffuse lobe does not depend on the rest.
        wiz = nx * wwx + ny * wwy + nz * wwz
        cos_i_geo = wwx * gx + wwy * gy + wwz * gz

        # Cosine sampling (sampling.concentric_disk, cosine_hemisphere) on wi's side.
        cx = 2.0 * u1 - 1.0
        cy = 2.0 * u2 - 1.0
        use_x = tl.abs(cx) > tl.abs(cy)
        safe_x = tl.where(cx == 0, 1.0, cx)
        safe_y = tl.where(cy == 0, 1.0, cy)
        r = tl.where(use_x, cx, cy)
        phi = tl.where(use_x, 0.7853981633974483 * (cy / safe_x), 1.5707963267948966 - 0.7853981633974483 * (cx / safe_y))
        r = tl.where((cx == 0) & (cy == 0), 0.0, r)
        lx = r * tl.cos(phi)
        ly = r * tl.sin(phi)
        lz = tl.sqrt_rn(tl.maximum(1.0 - (lx * lx + ly * ly), 0.0))
        lz = tl.where(wiz < 0, -lz, lz)
        pdf = tl.abs(lz) * 0.3183098861837907
        # Back to the world (frame.T @ wo), unit length.
        ox = sx * lx + tx * ly + nx * lz
        oy = sy * lx + ty * ly + ny * lz
        oz = sz * lx + tz * ly + nz * lz
        norm = tl.maximum(tl.sqrt_rn(ox * ox + oy * oy + oz * oz), 1e-30)
        ox, oy, oz = ox / norm, oy / norm, oz / norm
        cos_o_geo = ox * gx + oy * gy + oz * gz
        ok = ((lz * wiz < 0) == (cos_o_geo * cos_i_geo < 0)) & (cos_o_geo != 0) & (pdf > 0)
        side = tl.where(cos_o_geo >= 0, 1.0, -1.0)
        store3(out_dir_ptr, row * 3, m, ox, oy, oz)
        store3(out_org_ptr, row * 3, m, _offset1(px, gx * side, absolute, near, INT_SCALE),
             _offset1(py, gy * side, absolute, near, INT_SCALE), _offset1(pz, gz * side, absolute, near, INT_SCALE))
        store3(out_w_ptr, row * 3, m, tl.where(ok, ar, 0.0), tl.where(ok, ag, 0.0), tl.where(ok, ab, 0.0))
        tl.store(out_pdf_ptr + row, pdf, mask=m)

        # The light: a group by power (lights.LightSampler._sample_area), then its triangle's point.
        x = u4 * tl.load(cdf_ptr + groups - 1)
        # searchsorted(cdf, x, right=True), by bisection: the first entry above x.
        lo = tl.zeros([BLOCK], dtype=tl.int32)
        hi = tl.zeros([BLOCK], dtype=tl.int32) + groups
        for _ in range(steps):
            mid_g = (lo + hi) // 2
            active = lo < hi
            go = active & (tl.load(cdf_ptr + mid_g, mask=m & active, other=0.0) <= x)
            lo = tl.where(go, mid_g + 1, lo)
            hi = tl.where(active & ~go, mid_g, hi)
        g = tl.minimum(lo, groups - 1)
        prim = tl.load(group_prim_ptr + g, mask=m, other=0)
        pmf = tl.load(pmf_ptr + prim, mask=m, other=0.0)
        if CULLED:
            # A closed convex group: the faces that face the point, by the alias table of
            # its plane code (LightSampler._face_row), with u4 reused within the group.
            g_pmf = tl.load(group_pmf_ptr + g, mask=m, other=1.0)
            if groups > 1:
                below = tl.load(cdf_ptr + g - 1, mask=m & (g > 0), other=0.0)
                v = tl.minimum(tl.maximum((x - below) / tl.maximum(g_pmf, 1e-30), 0.0), 1.0 - 5.960464477539063e-08)
            else:
                v = u4
            slot = tl.load(slot_ptr + prim, mask=m, other=-1)
            culled = slot >= 0
            slot = tl.maximum(slot, 0)
            code = tl.zeros([BLOCK], dtype=tl.int64)
            for j in range(planes):
                at_p = slot * planes + j
                dist_p = px * tl.load(plane_n_ptr + at_p * 3, mask=m, other=0.0) + \
                    py * tl.load(plane_n_ptr + at_p * 3 + 1, mask=m, other=0.0) + \
                    pz * tl.load(plane_n_ptr + at_p * 3 + 2, mask=m, other=0.0) - \
                    tl.load(plane_off_ptr + at_p, mask=m, other=0.0)
                code = code + tl.where(dist_p > 0, 1, 0).to(tl.int64) * (1 << j)
            crow = tl.load(code_base_ptr + slot, mask=m, other=0) + code
            xk = v * faces
            col = tl.minimum(xk.to(tl.int64), faces - 1)
            at_a = crow * faces + col
            keep = (xk - col.to(tl.float32)) < tl.load(alias_prob_ptr + at_a, mask=m, other=1.0)
            col = tl.where(keep, col, tl.load(alias_col_ptr + at_a, mask=m, other=0))
            face = tl.load(cull_prim_ptr + slot * faces + col, mask=m, other=0)
            p_face = tl.load(face_pmf_ptr + crow * faces + col, mask=m, other=0.0)
            prim = tl.where(culled, face, prim)
            pmf = tl.where(culled, g_pmf * p_face, pmf)
        su = tl.sqrt_rn(u5)
        b1 = su * (1.0 - u6)
        b2 = su * u6
        at = tl.load(local_ptr + prim, mask=m, other=0) * 13
        qx = tl.load(pack_ptr + at, mask=m, other=0.0) + b1 * tl.load(pack_ptr + at + 3, mask=m, other=0.0) + \
            b2 * tl.load(pack_ptr + at + 6, mask=m, other=0.0)
        qy = tl.load(pack_ptr + at + 1, mask=m, other=0.0) + b1 * tl.load(pack_ptr + at + 4, mask=m, other=0.0) + \
            b2 * tl.load(pack_ptr + at + 7, mask=m, other=0.0)
        qz = tl.load(pack_ptr + at + 2, mask=m, other=0.0) + b1 * tl.load(pack_ptr + at + 5, mask=m, other=0.0) + \
            b2 * tl.load(pack_ptr + at + 8, mask=m, other=0.0)
        lnx = tl.load(pack_ptr + at + 9, mask=m, other=0.0)
        lny = tl.load(pack_ptr + at + 10, mask=m, other=0.0)
        lnz = tl.load(pack_ptr + at + 11, mask=m, other=0.0)
        area = tl.load(pack_ptr + at + 12, mask=m, other=0.0)
        ex, ey, ez = qx - px, qy - py, qz - pz
        dist = tl.sqrt_rn(ex * ex + ey * ey + ez * ez)
        inv = 1.0 / tl.maximum(dist, 1e-30)
        ex, ey, ez = ex * inv, ey * inv, ez * inv
        cos_l = tl.abs(ex * lnx + ey * lny + ez * lnz)
        l_pdf = dist * dist / (tl.maximum(area, 1e-30) * tl.maximum(cos_l, 1e-30))
        l_pdf = tl.where(cos_l > 1e-7, l_pdf, 0.0) * pmf
        lit = (l_pdf == l_pdf) & (l_pdf < float("inf")) & (l_pdf > 0) & (dist > 0)
        l_pdf = tl.where(lit, l_pdf, 0.0)
        dist = tl.where(lit, dist, 0.0)
        tm = tl.load(tri_mat_ptr + prim, mask=m, other=0)
        er, eg, eb = load3(emission_ptr, tm * 3, m)

        # The BSDF at the light's direction, and the power-heuristic weight.
        woz = nx * ex + ny * ey + nz * ez
        same = wiz * woz > 0
        cos_o = tl.abs(woz) * 0.3183098861837907
        b_pdf = tl.where(same, cos_o, 0.0)
        l2 = l_pdf * l_pdf
        w_mis = l2 / tl.maximum(l2 + b_pdf * b_pdf, 1e-30)
        cos_l_geo = ex * gx + ey * gy + ez * gz
        usable = (l_pdf > 0) & ((cos_l_geo * cos_i_geo > 0) == (woz * wiz > 0))
        if HAS_VALID:
            usable = usable & (tl.load(valid_ptr + row, mask=m, other=0) != 0)
        scale = w_mis / tl.maximum(l_pdf, 1e-30)
        t_r, t_g, t_b = load3(thr_ptr, row * 3, m)
        c_r = t_r * tl.where(same, ar * cos_o, 0.0) * tl.where(lit, er, 0.0) * scale
        c_g = t_g * tl.where(same, ag * cos_o, 0.0) * tl.where(lit, eg, 0.0) * scale
        c_b = t_b * tl.where(same, ab * cos_o, 0.0) * tl.where(lit, eb, 0.0) * scale
        usable = usable & (tl.maximum(tl.maximum(tl.abs(c_r), tl.abs(c_g)), tl.abs(c_b)) > 0)
        side_l = tl.where(cos_l_geo >= 0, 1.0, -1.0)
        store3(sh_org_ptr, row * 3, m, _offset1(px, gx * side_l, absolute, near, INT_SCALE),
             _offset1(py, gy * side_l, absolute, near, INT_SCALE), _offset1(pz, gz * side_l, absolute, near, INT_SCALE))
        store3(sh_dir_ptr, row * 3, m, ex, ey, ez)
        tl.store(sh_tmax_ptr + row, tl.where(usable, dist * (1.0 - 1e-4), 0.0), mask=m)
        store3(sh_c_ptr, row * 3, m, tl.where(usable, c_r, 0.0), tl.where(usable, c_g, 0.0), tl.where(usable, c_b, 0.0))


class DiffuseNEE:
    """The fused diffuse bounce of one tracer: the light tables it reads, taken from its
    :class:`~torchpt.lights.LightSampler` once. Call it as the tracer's ``_scatter_rows``
    for the diffuse kind with light sampling and masked shadow rays."""

    def __init__(self, lights, extent: float, masked_rows: bool = False, backend: str = "triton") -> None:
        self.lights = lights
        self.backend = backend
        self.absolute, self.near, self.int_scale = offset_constants(extent)
        self.groups = int(lights.group_prim.shape[0])
        self.cdf = lights.cdf.contiguous()
        self.group_prim = lights.group_prim.contiguous()
        self.pmf = lights.pmf.contiguous()
        self.local = lights.light_local.contiguous()
        self.pack = lights.tri_pack.contiguous()
        self.tri_mat = lights.tri_mat.contiguous()
        self.group_pmf = lights.group_pmf.contiguous()
        self.culled = bool(lights.culled_groups)
        if self.culled:
            self.planes, self.faces = int(lights.plane_off.shape[1]), int(lights.cull_prim.shape[1])
            self.cull = (lights.prim_slot, lights.plane_n, lights.plane_off, lights.code_base, lights.alias_prob,
                         lights.alias_col, lights.cull_prim, lights.face_pmf)
            self.cull = tuple(t.contiguous() for t in self.cull)
        else:  # never read
            self.planes, self.faces = 0, 1
            self.cull = (self.local, self.pmf, self.pmf, self.local, self.pmf, self.local, self.local, self.pmf)
        self._compiling = self._precompile(masked_rows) if backend == "triton" else None
        if backend == "c":
            t = dict(zip(("cdf", "group_prim", "pmf", "local", "pack", "tri_mat", "emission", "group_pmf", "slot",
                          "plane_n", "plane_off", "code_base", "alias_prob", "alias_col", "cull_prim", "face_pmf"),
                         self._tables()))
            t = {k: v.detach().to(torch.int64 if k in _INDEX_TABLES else torch.float32).contiguous()
                 for k, v in t.items()}
            self._c_tables = t  # kept alive: the struct holds their addresses
            self._c_lights = _Lights(**{k: v.data_ptr() for k, v in t.items()}, groups=self.groups,
                                     planes=self.planes, faces=self.faces, culled=int(self.culled))

    def _tables(self) -> tuple:
        return (self.cdf, self.group_prim, self.pmf, self.local, self.pack, self.tri_mat,
                self.lights.emission.contiguous(), self.group_pmf, *self.cull)

    def _precompile(self, masked_rows: bool):
        """The kernel's background compile for the tracer's launches (``masked_rows``: with
        a valid mask, as the fixed-shape loop calls it); None off CUDA."""
        f32 = torch.float32
        per_row = (f32, f32, f32, f32, f32, torch.int64, f32, torch.bool if masked_rows else torch.int64, f32)
        tables = tuple(t.dtype for t in self._tables())
        args = (*per_row, *tables, *(f32,) * 8, 1 << 20, self.groups, self.groups.bit_length(), self.planes,
                self.faces, self.absolute, self.near, 7)
        kwargs = dict(CULLED=self.culled, HAS_VALID=masked_rows, INT_SCALE=self.int_scale, BLOCK=BLOCK,
                      num_warps=WARPS)
        return triton_warmup.precompile(("diffuse-nee", self.culled, masked_rows), self.pmf.device,
                                        lambda: diffuse_nee_kernel.warmup(*args, grid=(1,), **kwargs))

    @staticmethod
    def takes(lights, plan, device: torch.device, dtype: torch.dtype, masked_shadows: bool,
              interpreter_ok: bool = False) -> str | None:
        """Which kernel serves this tracer, if one does: ``"triton"`` on CUDA with masked
        shadows (with ``interpreter_ok``, also on the CPU under Triton's interpreter),
        ``"c"`` on the CPU where its library builds; in float32, for triangle lights and
        nothing else that changes a diffuse vertex (textures, normal maps)."""
        if lights is None or dtype != torch.float32 or not (
                lights.env is None and lights.tri_lights and not lights.sphere_lights
                and lights.tex_emission is None and lights.num_area_lights > 0 and not plan.has_textures):
            return None
        if masked_shadows and triton_warmup.launches_on(device, interpreter_ok):
            return "triton"
        if device.type == "cpu" and _LIBRARY.available():
            return "c"
        return None

    def __call__(self, base_color, mid, direction, throughput, position, n, ng, u, valid) -> dict:
        rows = direction.shape[0]
        dev, dt = direction.device, direction.dtype
        out = {"direction": torch.empty(rows, 3, device=dev, dtype=dt), "origin": torch.empty(rows, 3, device=dev, dtype=dt),
               "weight": torch.empty(rows, 3, device=dev, dtype=dt), "pdf": torch.empty(rows, device=dev, dtype=dt),
               "delta": torch.zeros(rows, device=dev, dtype=torch.bool)}
        sh = (torch.empty(rows, 3, device=dev, dtype=dt), torch.empty(rows, 3, device=dev, dtype=dt),
              torch.empty(rows, device=dev, dtype=dt), torch.empty(rows, 3, device=dev, dtype=dt))
        if rows and self.backend == "c":
            return self._in_c(out, sh, base_color, mid, direction, throughput, position, n, ng, u, valid)
        if rows:
            triton_warmup.wait(self._compiling)
            u = u if u.stride(1) == 1 else u.contiguous()
            diffuse_nee_kernel[(triton.cdiv(rows, BLOCK),)](
                direction.contiguous(), throughput.contiguous(), position.contiguous(), n.contiguous(),
                ng.contiguous(), mid.contiguous(), u, valid if valid is not None else mid,
                base_color.contiguous(), *self._tables(),
                out["direction"], out["origin"], out["weight"], out["pdf"], *sh,
                rows, self.groups, self.groups.bit_length(), self.planes, self.faces, self.absolute, self.near,
                u.stride(0), CULLED=self.culled, HAS_VALID=valid is not None, INT_SCALE=self.int_scale, BLOCK=BLOCK, num_warps=WARPS)
        out["light"] = (sh[0], sh[1], sh[2], sh[3], None)
        return out

    def _in_c(self, out, sh, base_color, mid, direction, throughput, position, n, ng, u, valid) -> dict:
        """:meth:`__call__` on the CPU: the C kernel on row ranges in threads; the shadow
        rays come with their usable mask (unusable ones have t_max 0 and no contribution)."""
        lib = _LIBRARY.lib()
        rows = direction.shape[0]
        u = u if u.stride(1) == 1 else u.contiguous()
        ins = [t.detach().contiguous() for t in (direction, throughput, position, n, ng)]
        mid, color = mid.contiguous(), base_color.detach().to(torch.float32).contiguous()
        mask = None if valid is None else valid.contiguous().view(torch.uint8)
        usable = torch.empty(rows, dtype=torch.bool)
        ptrs = [t.data_ptr() for t in ins] + [mid.data_ptr(), u.data_ptr(), u.stride(0),
                                              None if mask is None else mask.data_ptr(), color.data_ptr(),
                                              ctypes.addressof(self._c_lights), self.absolute, self.near,
                                              self.int_scale]
        outs = [out["direction"], out["origin"], out["weight"], out["pdf"], *sh, usable]
        ptrs += [t.data_ptr() for t in outs]
        run_row_ranges(lambda r0, r1: lib.diffuse_nee_rows(r0, r1, *ptrs), rows, MIN_ROWS_PER_THREAD)
        out["light"] = (sh[0], sh[1], sh[2], sh[3], usable)
        return out


__all__ = ["available", "unavailable_reason", "DiffuseNEE"]
