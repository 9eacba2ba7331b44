"""The fused Triton path of the À-Trous filter (the CUDA fast path): host side.

One call is 1 + L launches and no other device work: ``pack_kernel`` writes the
row-planar workspace once, then ``level_kernel`` runs once per level, ping-ponging
between the workspace's two colour sets (kernels and layout: :mod:`.triton_kernels`).

Features are scaled once so that a tap's base-2 exponent is
log2 h − ‖Δx̂‖² − r_n·‖Δn̂‖² − ‖Δĉ‖², one FFMA per channel and one ``exp2`` per tap: the
guide by level 0's √(log2 e/φ), the colour by √(log2 e/φ_c,i), each level writing its
output already scaled for the next (the table of :func:`coefficients`).

Per-pixel φ maps (the learned model's, :mod:`.learned`) take the same kernels with
``PIXEL_PHI`` on: the features stay unscaled and each pixel reads its own factors
log2 e/φ of the level (:func:`pixel_factors`), and a per-pixel blend across the levels
(``blend``) is summed inside the level kernels.

The torch path in :mod:`torchpt.denoise.functional` is the reference; this one must
match it to 1e-4 relative (``tests/denoise/test_triton.py`` through
``TRITON_INTERPRET=1`` on CPU, ``scripts/check_denoise_cuda.py`` on CUDA). Variance
guidance, C ≠ 3 and autograd use the torch path.
"""

from __future__ import annotations

import functools
import math
import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import NamedTuple

import torch

from torchpt.denoise import triton_kernels as K
from torchpt.denoise.params import MAX_VALUE, PHI_MAX, PHI_MIN, decay_factors, decay_factors_on, decayed_phi_color

__all__ = ["available", "Coefficients", "coefficients", "PixelFactors", "pixel_factors", "atrous_fused", "launch_now",
           "distinct_launches", "compile_ahead", "stack_base_rows", "NonFiniteCount"]

_LOG2E = 1.4426950408889634
# Tiles: the pack kernel is one pass over the inputs (its shape hardly matters); a level
# program is one row of 128 base columns, 4 warps, 8 stacked pixels per thread
# (docs/denoiser.md has the tiles it was measured against).
# FMA contraction is asked for explicitly (Triton's default changes in 3.10): the fused
# path is checked against the torch reference to 1e-4 with it.
_PACK_BLOCK = (8, 64, 4)
_LEVEL_BLOCK = (1, 128, 4)


def available() -> bool:
    """True when triton imports."""
    return K.HAVE_TRITON


class Coefficients(NamedTuple):
    """Per-level constants of the fused path (see :func:`coefficients`)."""

    table: torch.Tensor  #: (L+1)×4 float32 on the device
    x_ratio: bool  #: φ_x may differ between levels (the kernel then multiplies by rx)

    @property
    def levels(self) -> int:
        return self.table.shape[0] - 1


def coefficients(phi_color, phi_normal, phi_position, color_decay: float, levels: int, device) -> Coefficients:
    """The fused path's per-level constants.

    With σ_i = √(log2 e / φ_c,i), φ_c,i = φ_c[i]·decay^i, row i < L of the table is
    [σ_{i+1}/σ_i, 1/σ_i, φ_n[0]/(4^i φ_n[i]), φ_x[0]/φ_x[i]] and row L is the pack
    kernel's [σ_0, √(log2 e/φ_n[0]), √(log2 e/φ_x[0]), 0]: features are scaled once so
    that a tap's exponent (base 2) is a plain sum of squared differences.

    Numbers are tabulated on the host (one copy to the device); tensor φ's (shape () or
    (L,), as from :class:`~torchpt.denoise.ATrous`) are combined on the device without a sync.
    Every φ (φ_c,i after the decay) is clamped to [PHI_MIN, PHI_MAX] as on the torch path,
    so no finite positive φ or decay gives an infinite or zero scale.
    """
    x_ratio = isinstance(phi_position, torch.Tensor) and phi_position.numel() > 1
    if not any(isinstance(p, torch.Tensor) for p in (phi_color, phi_normal, phi_position)):
        key = (float(phi_color), float(phi_normal), float(phi_position), float(color_decay), levels)
        return Coefficients(_host_table(*key, torch.device(device)), x_ratio)

    def per_level(p):
        # a number becomes a fill kernel, not a host→device copy (none is allowed while
        # atrous_graph captures)
        if isinstance(p, torch.Tensor):
            t = p.to(device=device, dtype=torch.float32).reshape(-1)
        else:
            t = torch.full((1,), float(p), device=device, dtype=torch.float32)
        t = t.expand(levels) if t.numel() == 1 else t[:levels]
        return t.clamp(PHI_MIN, PHI_MAX)

    i = torch.arange(levels, device=device, dtype=torch.float32)
    pc, pn, px = per_level(phi_color), per_level(phi_normal), per_level(phi_position)
    f = decay_factors_on(float(color_decay), levels + 1, device)
    pci = (torch.cat([pc, pc[-1:]]).double() * f).clamp(PHI_MIN, PHI_MAX).float()  # φ_c,0 … φ_c,L
    sig_all = torch.sqrt(_LOG2E / pci)
    sig = sig_all[:levels]
    nxt = sig_all[1:]  # σ_L (from φ_c[L−1]·decay^L): unused, finite
    # The ratios of per-level φ_n, φ_x can reach 1e±40 (beyond float32): kept within
    # 1e±30 so that they are never 0 or inf and ratio·‖Δ‖² is never 0·inf. The weight
    # differs from the torch path's only for features ≥1e15 or ≤1e-14 scaled units apart.
    rn = (pn[0] / (pn * torch.exp2(2.0 * i))).clamp(1e-30, 1e30)
    rows = torch.stack([nxt / sig, 1.0 / sig, rn, (px[0] / px).clamp(1e-30, 1e30)], dim=1)
    last = torch.stack([sig[0], torch.sqrt(_LOG2E / pn[0]), torch.sqrt(_LOG2E / px[0]), torch.zeros_like(sig[0])])
    return Coefficients(torch.cat([rows, last[None]]).contiguous(), x_ratio)


class PixelFactors(NamedTuple):
    """Per-pixel constants of the fused path (see :func:`pixel_factors`)."""

    maps: torch.Tensor  #: B×L×3×H×W float32 on the device, contiguous
    table: torch.Tensor  #: (L+1)×4 float32: :func:`coefficients`' table for unscaled features

    @property
    def levels(self) -> int:
        return self.maps.shape[1]

    @property
    def x_ratio(self) -> bool:
        return False


def pixel_factors(phi_color, phi_normal, phi_position, color_decay: float, levels: int, batch: int, height: int,
                  width: int, device) -> PixelFactors:
    """The fused path's constants for per-pixel φ's.

    Each φ is a number, a () or (L,) tensor or a B×(≥ L)×H×W map (the maps of
    :class:`~torchpt.denoise.LearnedATrous`); φ_c,i(p) = φ_c,i(p)·decay^i, and every φ
    is clamped to [PHI_MIN, PHI_MAX] as on the torch path. ``maps[:, i]`` holds, per
    pixel p, [log2 e/φ_c,i(p), log2 e/(4^i φ_n,i(p)), log2 e/φ_x,i(p)]: with the features
    unscaled (the table's scales are 1) a tap's exponent (base 2) is
    log2 h − Σ_g k_g(p)·‖Δf_g‖², with p's own factors. Every factor is finite and > 0
    (≥ log2 e / (4^15 PHI_MAX) ≈ 1e-29, a normal float32). Plain torch on the device:
    no host sync.
    """

    def planes(p) -> torch.Tensor:  # B×L×H×W or 1×L×1×1
        if isinstance(p, torch.Tensor):
            t = p.to(device=device, dtype=torch.float32)
            if t.dim() == 4:
                t = t[:, :levels]
            else:
                t = t.reshape(-1)
                t = (t.expand(levels) if t.numel() == 1 else t[:levels]).view(1, levels, 1, 1)
        else:  # clamped first: float32 cannot hold every float
            t = torch.full((1, levels, 1, 1), min(max(float(p), PHI_MIN), PHI_MAX), device=device, dtype=torch.float32)
        return t.clamp(PHI_MIN, PHI_MAX)

    pc = decayed_phi_color(planes(phi_color), float(color_decay))
    pn, px = planes(phi_normal), planes(phi_position)
    # the normal term's 1/s² = 4^-i, exact in float32
    inv_s2 = torch.exp2(-2.0 * torch.arange(levels, device=device, dtype=torch.float32)).view(1, levels, 1, 1)
    f = torch.stack(torch.broadcast_tensors(_LOG2E / pc, (_LOG2E / pn) * inv_s2, _LOG2E / px), dim=2)
    maps = f.expand(batch, levels, 3, height, width).contiguous()
    return PixelFactors(maps, _host_table(1.0, 1.0, 1.0, 1.0, levels, torch.device(device), unit=True))


@functools.lru_cache(maxsize=32)
def _host_table(pc: float, pn: float, px: float, decay: float, levels: int, device: torch.device,
                unit: bool = False) -> torch.Tensor:
    """The table for numeric φ's, cached per device (saves a host→device copy per call;
    nothing writes to it). ``unit``: the table of :func:`pixel_factors` (every scale and
    ratio 1: features unscaled, the factors in the per-pixel map)."""
    if unit:
        return torch.tensor([[1.0, 1.0, 1.0, 1.0]] * levels + [[1.0, 1.0, 1.0, 0.0]], dtype=torch.float32).to(device)

    def clamp(v: float) -> float:
        return min(max(v, PHI_MIN), PHI_MAX)

    pc = clamp(pc)
    sig = [math.sqrt(_LOG2E / clamp(pc * f)) for f in decay_factors(decay, levels + 1)]
    rows = [[sig[i + 1] / sig[i], 1.0 / sig[i], 4.0**-i, 1.0] for i in range(levels)]
    rows.append([sig[0], math.sqrt(_LOG2E / clamp(pn)), math.sqrt(_LOG2E / clamp(px)), 0.0])
    return torch.tensor(rows, dtype=torch.float32).to(device)


def _workspace(b: int, h: int, w: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Views (colour set A B×4×H×W, colour set B, guide B×6×H×W) of one row-planar
    B×H×14×pitch float32 buffer; the pitch is the width rounded up to 128 (a new pitch
    compiles anew)."""
    pitch = -(-w // 128) * 128
    buf = torch.empty((b, h, K.RP_CHANNELS, pitch), device=device, dtype=torch.float32)
    view = buf.permute(0, 2, 1, 3)  # B×14×H×pitch
    return view[:, : K.RP_SET, :, :w], view[:, K.RP_SET : K.RP_GUIDE, :, :w], view[:, K.RP_GUIDE :, :, :w]


def stack_base_rows(h: int, step: int, rows: int = K.ROWS) -> int:
    """Base rows of ``level_kernel``: full super-rows of rows·step image rows have step
    stacks each; the last has one per image row it reaches (≤ step)."""
    last = (h - 1) // (rows * step)
    return last * step + min(step, h - last * rows * step)


def launch_now(name: str, kernel, grid: tuple, args: tuple, kwargs: dict) -> None:
    """How :func:`atrous_fused` starts a kernel (``launch`` argument): at once. Another
    ``launch`` with this signature receives every launch instead (a benchmark records
    them to compile them for a target without running them)."""
    kernel[grid](*args, **kwargs)


def distinct_launches(record_call) -> list[tuple]:
    """The launches ``(kernel, grid, args, kwargs)`` of one fused call, one per distinct
    compile: ``record_call(launch)`` runs the call's host side with ``launch`` in place of
    :func:`launch_now` (nothing runs on the device). Launches are told apart by kernel,
    constexprs and options and the dtypes of the tensors, which is what separates the
    compiles of one call (its ints all share one specialisation)."""
    out: dict = {}

    def record(name, kernel, grid, args, kwargs):
        dtypes = tuple(a.dtype if isinstance(a, torch.Tensor) else None for a in args)
        out.setdefault((id(kernel), tuple(sorted(kwargs.items())), dtypes), (kernel, grid, args, kwargs))

    record_call(record)
    return list(out.values())


_COMPILED_AHEAD: dict[tuple, Future] = {}
_AHEAD_LOCK = threading.Lock()


def compile_ahead(key: tuple, device: torch.device, record_call) -> None:
    """Compile the kernels of a fused call all at once, one thread each, the first time a
    process makes a call of this ``key``: a default call needs 4 compiles of 0.4–16 CPU-s
    (``torchpt bench triton-compile``), nearly all of it in MLIR and LLVM, which release
    the GIL, so on a machine with the cores the first call waits for the slowest compile
    instead of their sum. A call of a key another thread is compiling (a warm-up started
    beside a render: :func:`torchpt.denoise.image.warm_denoiser`) waits for it rather
    than compiling the same kernels again. A failed compile is left to the launch, which
    compiles again and raises where it belongs."""
    with _AHEAD_LOCK:
        fut = _COMPILED_AHEAD.get(key)
        mine = fut is None
        if mine:
            fut = _COMPILED_AHEAD[key] = Future()
    if not mine:
        fut.result()
        return
    try:
        launches = distinct_launches(record_call)
        if len(launches) < 2:
            return
        index = device.index if device.index is not None else torch.cuda.current_device()

        def compile_one(launch) -> None:
            kernel, grid, args, kwargs = launch
            try:
                with torch.cuda.device(index):
                    kernel.warmup(*args, grid=grid, **kwargs)
            except Exception:  # noqa: BLE001 - see the docstring
                pass

        with ThreadPoolExecutor(max_workers=min(len(launches), os.cpu_count() or 1),
                                thread_name_prefix="torchpt-denoise-compile") as pool:
            list(pool.map(compile_one, launches))
    finally:
        fut.set_result(None)


def _pack(color, normal, position, albedo, coef: Coefficients, albedo_eps: float, count: bool, launch=launch_now):
    """Run ``pack_kernel``: returns (colour set A, set B, guide, non-finite count or None)."""
    b, _, h, w = color.shape
    ca, cb, gw = _workspace(b, h, w, color.device)
    cnt = torch.zeros(1, device=color.device, dtype=torch.int32) if count else ca
    a = albedo if albedo is not None else color
    sac = 0 if a.shape[1] == 1 else a.stride(1)
    bh, bw, nw = _PACK_BLOCK
    launch("pack_kernel", K.pack_kernel, (_cdiv(h, bh) * _cdiv(w, bw), b), (
        color, normal, position, a, ca, gw, cnt, coef.table[coef.levels],
        h, w, float(albedo_eps), MAX_VALUE,
        *color.stride(), *normal.stride(), *position.stride(),
        a.stride(0), sac, a.stride(2), a.stride(3),
        *ca.stride(), *gw.stride(),
    ), dict(HAS_ALBEDO=albedo is not None, COUNT=count, BLOCK_H=bh, BLOCK_W=bw, num_warps=nw,
            enable_fp_fusion=True))  # fmt: skip
    return ca, cb, gw, (cnt if count else None)


def _cdiv(a: int, b: int) -> int:
    return -(-a // b)


def _level(cw, gw, coef: "Coefficients | PixelFactors", level: int, *, work=None, out=None, albedo=None,
           albedo_eps=1e-3, blend=None, launch=launch_now):
    """One level from working colour ``cw`` (set A or B of the workspace) and guide ``gw``:
    writes ``work`` (the other set) and/or ``out`` (B×3×H×W, × albedo). ``blend``:
    (weights B×(L+1)×H×W, running sum B×3×H×W float32 with ``out``'s strides, the
    caller's colour) to add this level to the blend (``out`` then gets the blend)."""
    b, _, h, w = cw.shape
    wt = work if work is not None else cw  # dummy pointer when WORK is off
    o = out if out is not None else cw
    # the albedo is read by the output store only: the levels before share one compile
    # with and without it
    albedo = albedo if out is not None else None
    a = albedo if albedo is not None else cw
    sac = 0 if a.shape[1] == 1 else a.stride(1)
    pixel = isinstance(coef, PixelFactors)
    f = coef.maps if pixel else cw  # dummy pointer when PIXEL_PHI is off
    sf = f.stride() if pixel else (0,) * 5
    bl, acc, g = blend if blend is not None else (cw, cw, cw)
    sb = bl.stride() if blend is not None else (0,) * 4
    sg = g.stride() if blend is not None else (0,) * 4
    if blend is not None:
        if out is not None and out.stride() != acc.stride():
            raise ValueError("the blend's running sum must have the output's strides")
        so = acc.stride()
    else:
        so = o.stride()
    step = 2**level
    n_base = stack_base_rows(h, step)
    pitch, row = cw.stride(1), cw.stride(2)
    goff = (gw.storage_offset() - cw.storage_offset()) // pitch
    bh, bw, nw = _LEVEL_BLOCK
    launch("level_kernel", K.level_kernel, (_cdiv(n_base, bh) * _cdiv(w, bw), b), (
        cw, wt, o, a, coef.table, f, bl, acc, g,
        h, w, level, step, n_base, goff * pitch, float(albedo_eps),
        *cw.stride(), *so,
        a.stride(0), sac, a.stride(2), a.stride(3),
        *sf, *sb, *sg,
    ), dict(HAS_MASK=level == 0, X_RATIO=coef.x_ratio, PIXEL_PHI=pixel, BLEND=blend is not None,
            WORK=work is not None, FINAL=out is not None, HAS_ALBEDO=albedo is not None,
            ROWS=K.ROWS, BLOCK_H=bh, BLOCK_W=bw, RP_ROW=row, RP_PITCH=pitch,
            num_warps=nw, enable_fp_fusion=True))  # fmt: skip


def atrous_fused(
    color: torch.Tensor,
    normal: torch.Tensor,
    position: torch.Tensor,
    albedo: torch.Tensor | None,
    coef: "Coefficients | PixelFactors",
    *,
    albedo_eps: float,
    return_levels: bool = False,
    count: bool = True,
    blend: torch.Tensor | None = None,
    blend_base: torch.Tensor | None = None,
    launch=launch_now,
) -> tuple[list[torch.Tensor], "NonFiniteCount | None"]:
    """The whole filter with the fused kernels.

    Args:
        color, normal, position: B×3×H×W, any float dtype and strides.
        albedo: None, B×1×H×W or B×3×H×W (demodulation as in :func:`~torchpt.denoise.atrous`).
        coef: from :func:`coefficients` (per-level φ's) or :func:`pixel_factors`
            (per-pixel φ's); L ≥ 1.
        return_levels: return every level's output, not just the last.
        count: also count the non-finite colour pixels (a :class:`NonFiniteCount`; its
            ``tensor`` is an int32 device tensor of shape (1,), ``int()`` reads it).
        blend: B×(L+1)×H×W per-pixel weights (any float dtype and strides): the output
            is w_0·c_0 + Σ_i w_i·c_i, c_i the level-i image (remodulated) and c_0
            ``blend_base`` (default ``color``; B×3×H×W, NaN/Inf → 0), summed inside the
            level kernels. Not with ``return_levels``.
        launch: starts each kernel, ``launch(name, kernel, grid, args, kwargs)``
            (default :func:`launch_now`).
    Returns:
        ([c_L] or [c_1 … c_L], each B×3×H×W in color's dtype, remodulated; with
        ``blend``, [the blend]), count or None.
    """
    if not K.HAVE_TRITON:
        raise RuntimeError("triton is not importable")
    levels = coef.levels
    b, nc, h, w = color.shape
    if nc != 3 or normal.shape[1] != 3 or position.shape[1] != 3 or levels < 1:
        raise ValueError("the fused path needs 3-channel colour, normal and position and L >= 1")
    if isinstance(coef, PixelFactors) and tuple(coef.maps.shape) != (b, levels, 3, h, w):
        raise ValueError(f"pixel factors of shape {tuple(coef.maps.shape)} for a {b}×3×{h}×{w} colour")
    if launch is launch_now and color.is_cuda and not torch.cuda.is_current_stream_capturing():
        key = (color.device, color.dtype, normal.dtype, position.dtype,
               None if albedo is None else (albedo.dtype, albedo.shape[1]), levels, -(-w // 128),
               isinstance(coef, PixelFactors), coef.x_ratio, blend is not None, return_levels, count)
        compile_ahead(key, color.device, lambda record: atrous_fused(
            color, normal, position, albedo, coef, albedo_eps=albedo_eps, return_levels=return_levels, count=count,
            blend=blend, blend_base=blend_base, launch=record))
    run = None
    if blend is not None:
        base = color if blend_base is None else blend_base
        if return_levels or tuple(blend.shape) != (b, levels + 1, h, w) or tuple(base.shape) != (b, 3, h, w):
            raise ValueError(f"blend: B×(L+1)×H×W = {(b, levels + 1, h, w)} weights and a B×3×H×W base, "
                             f"without return_levels; got {tuple(blend.shape)}, {tuple(base.shape)}")
        # the running sum Σ w_j·c_j (demodulated), in the output's (contiguous) strides
        run = (blend, torch.empty((b, 3, h, w), device=color.device, dtype=torch.float32), base)
    ca, cb, gw, cnt = _pack(color, normal, position, albedo, coef, albedo_eps, count, launch)
    packed = None
    if cnt is not None and cnt.is_cuda and not torch.cuda.is_current_stream_capturing():
        packed = torch.cuda.Event()
        packed.record()
    outs = []
    cur, nxt = ca, cb
    for i in range(levels):
        last = i == levels - 1
        out = torch.empty((b, 3, h, w), device=color.device, dtype=color.dtype) if (last or return_levels) else None
        _level(cur, gw, coef, i, work=None if last else nxt, out=out, albedo=albedo, albedo_eps=albedo_eps, blend=run,
               launch=launch)
        if out is not None:
            outs.append(out)
        cur, nxt = nxt, cur
    return outs, (NonFiniteCount(cnt, packed) if cnt is not None else None)


class NonFiniteCount:
    """The pack kernel's count of non-finite colour pixels, read by ``int()``.

    On CUDA the value is copied on a side stream once the pack kernel is done (``packed``),
    so reading it waits for that kernel only, not for the level kernels queued after it:
    a call returns while its levels still run, and back-to-back calls keep the GPU fed."""

    def __init__(self, cnt: torch.Tensor, packed: "torch.cuda.Event | None") -> None:
        self.tensor = cnt  #: int32 device tensor of shape (1,)
        self._packed = packed

    def __int__(self) -> int:
        if self._packed is None:
            return int(self.tensor)
        side = _side_stream(self.tensor.device)
        side.wait_event(self._packed)
        with torch.cuda.stream(side):
            host = torch.empty(1, dtype=self.tensor.dtype, pin_memory=True)
            host.copy_(self.tensor, non_blocking=True)
            done = torch.cuda.Event()
            done.record(side)
        self.tensor.record_stream(side)  # its memory is not reused before the copy ran
        done.synchronize()
        return int(host[0])


_SIDE_STREAMS: dict = {}


def _side_stream(device: torch.device):
    key = device.index if device.index is not None else torch.cuda.current_device()
    if key not in _SIDE_STREAMS:
        _SIDE_STREAMS[key] = torch.cuda.Stream(device=key)
    return _SIDE_STREAMS[key]

