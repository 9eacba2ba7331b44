#!/usr/bin/env python
"""Verify and time the denoiser's CUDA fast paths in one run (issue 3's H100 targets).

    python scripts/check_denoise_fast_cuda.py --out denoise_fast.json        # ≈ 3–4 min on an H100
    python scripts/check_denoise_fast_cuda.py --dry-run --out /tmp/dry.json  # CPU, TRITON_INTERPRET=1

Targets at 1920×1080, fp32 colour/normal/position, L = 5: fused path ≤ 0.5 ms, torch path
≤ 5 ms, time per level growing ≤ 1.5× from level 0 to 7. Stages, in order; each one
reports its failures and the run goes on, and a time budget (--budget-s) skips what is left:

 A. every fused variant (triton_atrous.Variant) at the target size: max relative error
    against the torch fp32 path on two inputs (random G-buffer with wide φ's, so weights
    are far from 0 and 1; scene-like G-buffer with albedo), ms of the whole ``atrous()``
    call and of the kernels alone (CUDA events, median), registers and spills;
 B. the fastest correct variants and the default on the edge suite: odd sizes, B = 2,
    NaN/Inf colour, transposed/channels-last/sliced inputs, fp16, 1- and 3-channel
    albedo, per-level φ's, steps larger than the image;
 C. ms per level 0 … 7 for the best variant, also in stripe launch order;
 D. the best variant's 1 + L launches replayed as a CUDA graph (launch overhead);
 E. the torch path: eager (no-grad levels and the generic autograd-capable level), per
    level, and ``backend='compile'`` (compile time, error, ms);
 F. guide precision: the torch path with fp16/bf16 guides vs fp32 (why guides stay fp32).

It prints a summary table and a recommended ``DEFAULT_VARIANT``, and writes everything
as JSON to --out. Exit status 0 when every target is met, 2 when the run finished but a
target was missed or a check failed, 1 when it could not run.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import math
import os
import sys
import time
import traceback
import warnings
from pathlib import Path

if "--dry-run" in sys.argv:  # must precede the first triton import
    os.environ["TRITON_INTERPRET"] = "1"

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import check_denoise_cuda as cdc  # noqa: E402
from bench_denoise import copy_bandwidth, random_gbuffer, synth_scene, timeit, to_t  # noqa: E402

from torchpt.denoise import atrous  # noqa: E402
from torchpt.denoise import functional as Fn  # noqa: E402
from torchpt.denoise import triton_atrous as T  # noqa: E402
from torchpt.io.atomic import write_text_atomic  # noqa: E402

RTOL = 1e-4
TARGET_FUSED_MS = 0.5
TARGET_TORCH_MS = 5.0
TARGET_GROWTH = 1.5
# phi's that keep weights away from 0 and 1 on a random G-buffer (unit normals, x in [0, 10]^3)
WIDE = dict(phi_color=64.0, phi_normal=4.0, phi_position=400.0)

# The candidates of stage A: layouts × load width × tap loop × tile × warps (pixels per
# thread = block_h·block_w·rows / (32·num_warps)). pl-16x32w4 is the old kernel's shape.
VARIANTS = [
    "pl-16x32w4",
    "pl-8x32w4",
    "pl-8x32w4-dyn",
    "il-8x32w4-dyn",
    "il-vec-8x32w4",
    "il-vec-8x32w8",
    "il-vec-16x16w8",
    "il-vec-8x32w4-dyn",
    "il-vec-8x32w8-dyn",
    "il-vec-8x16w4-dyn",
    "il-vec-4x32w4-dyn",
    "il-vec-16x16w4-dyn",
    "il-vec-16x32w4-dyn",
    "il-vec-16x32w8-dyn",
    "il-vec-8x64w4-dyn",
    "il-vec-8x64w8-dyn",
    "il-vec-4x64w4-dyn",
    "il-vec-8x32w4-dyn-p2",
    "il-vec-8x16w4-dyn-p2",
    "pl-4x32w4-r4",
    "pl-2x64w4-r4",
    "pl-1x128w4-r4",
    "pl-8x32w4-r2",
    "il-4x32w4-r4",
    "pl-1x128w4-r8",
    "rp-1x128w4-r8",
    "rp-1x64w2-r8",
    "rp-1x128w4-r4",
    "rp-1x128w4-r8-sym",
    "rp-1x128w4-r4-sym",
    "rp-1x64w2-r8-sym",
]
DRY_VARIANTS = ["il-vec-8x32w4", "pl-8x32w4-dyn"]


class Budget:
    def __init__(self, seconds: float):
        self.t0 = time.perf_counter()
        self.seconds = seconds

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def left(self) -> float:
        return self.seconds - self.elapsed()


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return cdc.rel_err(a.float(), b.float())


def short(e: BaseException) -> str:
    return f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"


def fatal_cuda(e: BaseException) -> bool:
    """A CUDA error that poisons the context (nothing on the device can run after it)."""
    s = str(e).lower()
    return any(k in s for k in ("illegal memory access", "unspecified launch failure", "device-side assert", "misaligned address"))


def failed(rec: dict, e: BaseException, res: dict) -> bool:
    """Record a failure in ``rec``; True (and ``res['fatal']`` set) if CUDA is gone."""
    rec["ok"] = False
    rec["error"] = short(e)
    traceback.print_exc(limit=3)
    if fatal_cuda(e):
        res["fatal"] = rec["error"]
    return "fatal" in res


def sync(dev) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def med(fn, dev, args) -> float:
    if args.warm_only:  # a warm-up worker only compiles: one call, no timing
        fn()
        return math.nan
    return timeit(fn, dev, warmup=args.warmup, repeats=args.repeats)


class Workers:
    """Warm-up worker processes: they run stage A's and B's calls (``--warm-only``), or the
    compiled torch path once (``--warm-compile``), on the same shapes, so triton's and
    inductor's on-disk caches turn the timed run's compiles into cache hits."""

    def __init__(self, names, args):
        import subprocess
        import tempfile

        self.tmp = Path(tempfile.mkdtemp(prefix="denoise_warm_"))
        common = [sys.executable, str(Path(__file__).resolve()), "--warm-only", "--size", f"{args.h}x{args.w}", "--levels", str(args.levels)]
        common += ["--dry-run"] if args.dry_run else []
        jobs = max(1, min(args.jobs, len(names)))
        cmds = {f"triton{j}": common + ["--variants", ",".join(names[j::jobs])] for j in range(jobs)}
        if not args.skip_compile:
            cmds["compile"] = common + ["--variants", "", "--warm-compile"]
        self.procs = {}
        for key, cmd in cmds.items():
            log = open(self.tmp / f"{key}.log", "w")
            proc = subprocess.Popen(cmd + ["--out", str(self.tmp / f"{key}.json")], stdout=log, stderr=subprocess.STDOUT)
            self.procs[key] = (proc, log)
        self.result: dict = {"jobs": jobs, "logs": str(self.tmp)}

    def wait(self, prefix: str, timeout: float) -> dict:
        """Wait (at most ``timeout`` s in all) for the workers whose key starts with ``prefix``."""
        import subprocess

        end = time.perf_counter() + max(5.0, timeout)
        for key, (proc, log) in list(self.procs.items()):
            if not key.startswith(prefix):
                continue
            try:
                proc.wait(timeout=max(1.0, end - time.perf_counter()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                self.result.setdefault("killed", []).append(key)
            log.close()
            del self.procs[key]
            f = self.tmp / f"{key}.json"
            w = json.loads(f.read_text()) if f.exists() else {}
            if "compile_first_call_s" in w:
                self.result["compile_cold_first_call_s"] = w["compile_first_call_s"]
            self.result.setdefault("errors", []).extend(
                r["variant"] + ": " + r["error"] for r in w.get("variants", []) if "error" in r
            )
        return self.result


# ---------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------


def scene_inputs(h: int, w: int, dev):
    d = synth_scene(h, w)
    return tuple(to_t(d[k], dev) for k in ("color", "normal", "position", "albedo"))


def edge_cases(dev, dry: bool):
    """(label, atrous kwargs builder) of the edge suite; small shapes in the dry run."""
    cdc.DEV = str(dev)
    s = (lambda big, small: small) if dry else (lambda big, small: big)
    cases = []

    def nonfinite():
        c, n, x = cdc.make(s((2, 67, 131), (2, 13, 19)), torch.float32, 1)
        c[0, :, 4, 5] = float("nan")
        c[1, 2, 7:9, 3] = float("inf")
        c[0, :, 0:5, 0:5] = float("nan")  # a centre with no valid level-0 neighbour
        return (c, n, x), dict(levels=5 if not dry else 2)

    def layout(name, dtype, levels):
        def f():
            return cdc.make(s((2, 97, 203), (1, 11, 21)), dtype, 2, name), dict(levels=levels if not dry else 2)

        return f

    def albedo(ch):
        def f():
            shape = s((1, 64, 96), (1, 12, 16))
            c, n, x = cdc.make(shape, torch.float32, 3, "sliced")
            g = torch.Generator(device="cpu").manual_seed(4)
            a = (torch.rand(shape[0], ch, shape[1], shape[2], generator=g) * 0.9 + 0.05).to(dev)
            a[0, 0, 3, 3] = float("nan")
            lv = 4 if not dry else 2
            phic = torch.linspace(0.5, 8.0, lv, device=dev)
            return (c, n, x), dict(levels=lv, albedo=a, phi_color=phic, phi_normal=0.3, color_decay=1.0)

        return f

    cases.append(("nonfinite B=2", nonfinite))
    cases.append(("transposed L=8", layout("transposed", torch.float32, 8)))
    cases.append(("channels_last fp16", layout("channels_last", torch.float16, 3)))
    cases.append(("albedo 1ch, per-level phi", albedo(1)))
    cases.append(("albedo 3ch, per-level phi", albedo(3)))
    return cases


# ---------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------


def stage_variants(names, data, dev, args, budget, res):
    """A: error on two inputs, ms per call and per kernels, registers."""
    (cr, nr, xr), ref_random, (cs, ns, xs, als), ref_scene = data
    L = args.levels
    coef = T.coefficients(Fn.DEFAULT_PHI_COLOR, Fn.DEFAULT_PHI_NORMAL, Fn.DEFAULT_PHI_POSITION, 0.5, L, dev)
    rows = []
    for name in names:
        row: dict = {"variant": name}
        rows.append(row)
        if budget.left() < args.reserve_s:
            row["error"] = "skipped: time budget"
            continue
        t0 = time.perf_counter()
        try:
            with T.use_variant(name) as v, torch.no_grad():
                row["err_random"] = rel_err(atrous(cr, nr, xr, levels=L, backend="triton", **WIDE), ref_random)
                row["err_scene"] = rel_err(atrous(cs, ns, xs, albedo=als, levels=L, backend="triton"), ref_scene)
                row["ok"] = row["err_random"] <= RTOL and row["err_scene"] <= RTOL
                row["call_ms"] = med(lambda: atrous(cr, nr, xr, levels=L, backend="triton"), dev, args)
                row["kernels_ms"] = med(lambda: T.atrous_fused(cr, nr, xr, None, coef, albedo_eps=1e-3, count=False, variant=v), dev, args)
                cw, gw, _ = T.pack(cr, nr, xr, None, coef, 1e-3, v.layout, False)
                k = T.run_level(v, cw, gw, coef, min(1, L - 1), mask=False, work=T.partner(cw))
                row["n_regs"] = getattr(k, "n_regs", None)
                row["n_spills"] = getattr(k, "n_spills", None)
                row["px_per_thread"] = v.block_h * v.block_w / (32 * v.num_warps)
        except Exception as e:  # noqa: BLE001 - report and go on
            if failed(row, e, res):
                break
        finally:
            row["seconds"] = time.perf_counter() - t0
        print(
            f"  {name:22} ok={row.get('ok')!s:5} err {row.get('err_random', float('nan')):.1e}/{row.get('err_scene', float('nan')):.1e}"
            f"  call {row.get('call_ms', float('nan')):8.3f} ms  kernels {row.get('kernels_ms', float('nan')):8.3f} ms"
            f"  regs {row.get('n_regs')} spills {row.get('n_spills')}  ({row['seconds']:.1f} s){'  ' + row['error'] if 'error' in row else ''}",
            flush=True,
        )
    res["variants"] = rows
    return rows


def stage_edges(names, dev, args, budget, res):
    """B: the edge suite for a few variants."""
    out = {}
    for name in names:
        if budget.left() < args.reserve_s:
            out[name] = {"error": "skipped: time budget"}
            continue
        rec: dict = {"cases": {}}
        out[name] = rec
        try:
            for label, make in edge_cases(dev, args.dry_run):
                (c, n, x), kw = make()
                with warnings.catch_warnings(record=True) as caught, torch.no_grad(), T.use_variant(name):
                    warnings.simplefilter("always")
                    a = atrous(c, n, x, backend="triton", **kw)
                    warned_triton = [str(w.message) for w in caught if issubclass(w.category, Fn.NonFiniteInputWarning)]
                    caught.clear()
                    b = atrous(c, n, x, backend="torch", **kw)
                    warned_torch = [str(w.message) for w in caught if issubclass(w.category, Fn.NonFiniteInputWarning)]
                tol = RTOL if c.dtype == torch.float32 else 1e-3  # fp16 output: one ulp of the format
                e = rel_err(a, b)
                # the fused path's count (read once its pack kernel is done) is the torch path's
                ok = e <= tol and a.dtype == b.dtype and bool(torch.isfinite(a).all()) and warned_triton == warned_torch
                rec["cases"][label] = {"err": e, "tol": tol, "ok": ok, "warnings_match": warned_triton == warned_torch}
            rec["ok"] = all(r["ok"] for r in rec["cases"].values())
        except Exception as e:  # noqa: BLE001
            if failed(rec, e, res):
                break
        bad = [k for k, r in rec["cases"].items() if not r["ok"]]
        print(f"  {name:22} edge suite ok={rec.get('ok')}  {('failed: ' + ', '.join(bad)) if bad else ''}{rec.get('error', '')}", flush=True)
    res["edge_suite"] = out
    return out


def per_level_triton(v, c, n, x, dev, args):
    coef = T.coefficients(Fn.DEFAULT_PHI_COLOR, Fn.DEFAULT_PHI_NORMAL, Fn.DEFAULT_PHI_POSITION, 0.5, 8, dev)
    with torch.no_grad():
        cw, gw, _ = T.pack(c, n, x, None, coef, 1e-3, v.layout, False)
        wk = T.partner(cw)
        return [med(lambda: T.run_level(v, cw, gw, coef, i, mask=False, work=wk), dev, args) for i in range(args.max_level + 1)]


def stage_levels(best, c, n, x, dev, args, budget, res):
    """C: ms per level 0 … 7 for the best variant, row-major and stripe launch orders."""
    out = {}
    v0 = T.Variant.parse(best)
    # Stripe launch orders exist only for one-pixel-per-thread kernels (Variant.rows == 1).
    for v in [v0] + ([dataclasses.replace(v0, stripe=k) for k in (4, 16)] if v0.rows == 1 else []):
        if budget.left() < args.reserve_s:
            out[v.name] = {"error": "skipped: time budget"}
            continue
        try:
            ts = per_level_triton(v, c, n, x, dev, args)
            out[v.name] = {"ms": ts, "growth": ts[-1] / ts[0], "sum_0_to_L": sum(ts[: args.levels])}
            print(f"  {v.name:22} " + " ".join(f"{t:7.3f}" for t in ts) + f"   last/first {ts[-1] / ts[0]:.2f}x", flush=True)
        except Exception as e:  # noqa: BLE001
            out[v.name] = {}
            if failed(out[v.name], e, res):
                break
    res["per_level_triton"] = out
    return out


def stage_graph(best, c, n, x, dev, args, res):
    """D: one call's launches replayed as a CUDA graph, through the public
    :func:`torchpt.denoise.atrous_graph` (the non-finite count included)."""
    from torchpt.denoise import atrous_graph

    v = T.Variant.parse(best)
    coef = T.coefficients(Fn.DEFAULT_PHI_COLOR, Fn.DEFAULT_PHI_NORMAL, Fn.DEFAULT_PHI_POSITION, 0.5, args.levels, dev)
    try:
        with torch.no_grad(), T.use_variant(v):
            ref = T.atrous_fused(c, n, x, None, coef, albedo_eps=1e-3, count=False, variant=v)[0][-1]
            stream_ms = med(lambda: T.atrous_fused(c, n, x, None, coef, albedo_eps=1e-3, count=False, variant=v), dev, args)
            g = atrous_graph(c, n, x, levels=args.levels)
            g()
            sync(dev)
            e = rel_err(g.output, ref)
            graph_ms = med(g, dev, args)
        res["cuda_graph"] = {"variant": best, "stream_ms": stream_ms, "graph_ms": graph_ms, "err_vs_stream": e,
                             "api": "atrous_graph"}
        print(f"  {best}: stream {stream_ms:.3f} ms, atrous_graph replay {graph_ms:.3f} ms (err {e:.1e})", flush=True)
    except Exception as e:  # noqa: BLE001
        res["cuda_graph"] = {"error": short(e)}
        print(f"  cuda graph: {short(e)}", flush=True)


def stage_torch(c, n, x, ref, dev, args, budget, res):
    """E: the torch path, eager and compiled."""
    L = args.levels
    out: dict = {}
    res["torch_path"] = out
    pc, pn, px, sl = (torch.full((L,), v, device=dev) for v in (Fn.DEFAULT_PHI_COLOR, Fn.DEFAULT_PHI_NORMAL, Fn.DEFAULT_PHI_POSITION, 4.0))
    with torch.no_grad():
        try:
            out["eager_ms"] = med(lambda: atrous(c, n, x, levels=L, backend="torch"), dev, args)
            out["eager_generic_ms"] = med(lambda: Fn._filter_torch(c, n, x, pc, pn, px, sl, None, None, L, 0.5, False, nograd=False), dev, args)
            g = Fn._filter_torch(c, n, x, pc, pn, px, sl, None, None, L, 0.5, False, nograd=False)[0]
            out["eager_generic_err"] = rel_err(g, ref)
            print(f"  eager (no-grad levels) {out['eager_ms']:.3f} ms, eager generic level {out['eager_generic_ms']:.3f} ms (err {out['eager_generic_err']:.1e})", flush=True)
            ts = []
            ws: dict = {"max_pad": 2 ** (args.max_level + 1)}
            for i in range(args.max_level + 1):
                s = 2**i
                sc = (torch.rsqrt(pc[0] * 0.5**i), torch.rsqrt(pn[0]) / s, torch.rsqrt(px[0]))
                ts.append(med(lambda: Fn._level_nograd(c, n, x, s, sc, ws), dev, args))
            out["eager_per_level_ms"] = ts
            out["eager_growth"] = ts[-1] / ts[0]
            print("  eager per level " + " ".join(f"{t:7.3f}" for t in ts) + f"   last/first {ts[-1] / ts[0]:.2f}x", flush=True)
        except Exception as e:  # noqa: BLE001
            out["eager_error"] = short(e)
            print(f"  eager: {short(e)}", flush=True)
        if args.skip_compile:
            out["compile"] = {"error": "skipped (--skip-compile)"}
        elif budget.left() < args.compile_s:
            out["compile"] = {"error": f"skipped: {budget.left():.0f} s left of the budget, compile needs ~{args.compile_s:.0f} s"}
        else:
            rec: dict = {}
            out["compile"] = rec
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    t0 = time.perf_counter()
                    a = atrous(c, n, x, levels=L, backend="compile")
                    sync(dev)
                    rec["first_call_s"] = time.perf_counter() - t0
                fell_back = [str(w.message) for w in caught if "torch.compile failed" in str(w.message)]
                rec["fell_back"] = fell_back[0] if fell_back else None
                rec["err"] = rel_err(a, ref)
                rec["ms"] = med(lambda: atrous(c, n, x, levels=L, backend="compile"), dev, args)
                cold = res.get("warm_up", {}).get("compile_cold_first_call_s")
                rec["cold_first_call_s"] = cold  # in the warm-up worker, before the caches were filled
                print(f"  compile: first call {rec['first_call_s']:.1f} s" + (f" (cold, in the warm-up: {cold:.1f} s)" if cold else "")
                      + f", then {rec['ms']:.3f} ms (err {rec['err']:.1e}){' FELL BACK: ' + fell_back[0] if fell_back else ''}", flush=True)  # fmt: skip
            except Exception as e:  # noqa: BLE001
                rec["error"] = short(e)
                print(f"  compile: {short(e)}", flush=True)


def stage_guides(scene, dev, res):
    """F: half-precision guides through the torch path (exact otherwise) vs fp32."""
    c, n, x, a = scene
    out = {}
    try:
        with torch.no_grad():
            ref = atrous(c, n, x, albedo=a, backend="torch")
            for label, nn_, xx in (
                ("normal fp16", n.half().float(), x),
                ("position fp16", n, x.half().float()),
                ("position bf16", n, x.bfloat16().float()),
            ):
                out[label] = rel_err(atrous(c, nn_, xx, albedo=a, backend="torch"), ref)
        print("  " + ", ".join(f"{k}: {v:.1e}" for k, v in out.items()) + f"  (tolerance {RTOL:.0e})", flush=True)
    except Exception as e:  # noqa: BLE001
        out["error"] = short(e)
        print(f"  guides: {short(e)}", flush=True)
    res["guide_precision"] = out


# ---------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--dry-run", action="store_true", help="CPU through TRITON_INTERPRET=1, tiny sizes (tests the script)")
    p.add_argument("--size", default=None, help="HxW (default 1080x1920; dry run 24x40)")
    p.add_argument("--levels", type=int, default=None, help="L (default 5; dry run 2)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls per measurement (default 25; dry run 1)")
    p.add_argument("--warmup", type=int, default=None, help="untimed calls first (default 3; dry run 1)")
    p.add_argument("--variants", default=None, help="comma-separated Variant names (default: the built-in grid)")
    p.add_argument("--edge-top", type=int, default=3, help="how many of the fastest correct variants get the edge suite")
    p.add_argument("--budget-s", type=float, default=270.0, help="stop starting new work after this many seconds")
    p.add_argument("--reserve-s", type=float, default=15.0, help="a stage item starts only with this much budget left")
    p.add_argument("--compile-s", type=float, default=100.0, help="torch.compile runs only with this much budget left")
    p.add_argument("--skip-compile", action="store_true")
    p.add_argument("--jobs", type=int, default=None,
                   help="processes that compile the variants in parallel before the timed run "
                   "(default min(8, cores/2) on CUDA, 1 = no warm-up in the dry run)")  # fmt: skip
    p.add_argument("--warm-only", action="store_true", help=argparse.SUPPRESS)  # a warm-up worker
    p.add_argument("--warm-compile", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    dry = args.dry_run
    dev = torch.device("cpu" if dry else "cuda")
    if not dry and not torch.cuda.is_available():
        print("FAIL: CUDA is not available")
        return 1
    if not T.available():
        print("FAIL: triton is not importable (or TORCHPT_DENOISE_NO_TRITON=1)")
        return 1
    h, w = (int(v) for v in (args.size or ("24x40" if dry else "1080x1920")).split("x"))
    args.h, args.w = h, w
    if args.jobs is None:
        args.jobs = 1 if dry else min(8, max(1, (os.cpu_count() or 2) // 2))
    args.levels = args.levels or (2 if dry else 5)
    args.repeats = args.repeats or (1 if dry else 25)
    args.warmup = args.warmup or (1 if dry else 3)
    args.max_level = 2 if dry else 7
    names = [v for v in args.variants.split(",") if v] if args.variants is not None else (DRY_VARIANTS if dry else VARIANTS)
    budget = Budget(args.budget_s)

    import triton

    res: dict = {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name] + sys.argv),
        "device": torch.cuda.get_device_name() if not dry else "cpu (triton interpreter)",
        "torch": torch.__version__,
        "triton": triton.__version__,
        "size": [h, w],
        "levels": args.levels,
        "repeats": args.repeats,
        "default_variant": T.DEFAULT_VARIANT.name,
        "targets": {"fused_ms": TARGET_FUSED_MS, "torch_ms": TARGET_TORCH_MS, "growth": TARGET_GROWTH, "rtol": RTOL},
    }
    print(f"# check_denoise_fast_cuda on {res['device']}  torch {torch.__version__}  triton {triton.__version__}  {h}x{w} L={args.levels}")

    def write():
        res["seconds"] = budget.elapsed()
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.out, json.dumps(res, indent=2, default=str))

    try:
        # ---------------------------------------------------------------- inputs / refs
        cr, nr, xr = random_gbuffer(h, w, dev, seed=0)
        scene = scene_inputs(h, w, dev)
        with torch.no_grad():
            ref_random = atrous(cr, nr, xr, levels=args.levels, backend="torch", **WIDE)
            ref_scene = atrous(*scene[:3], albedo=scene[3], levels=args.levels, backend="torch")
            ref_plain = atrous(cr, nr, xr, levels=args.levels, backend="torch")
        if args.warm_only:
            stage_variants(names, ((cr, nr, xr), ref_random, scene, ref_scene), dev, args, budget, res)
            stage_edges(names, dev, args, budget, res)
            if args.warm_compile:
                t0 = time.perf_counter()
                with torch.no_grad():
                    atrous(cr, nr, xr, levels=args.levels, backend="compile")
                sync(dev)
                res["compile_first_call_s"] = time.perf_counter() - t0
            return 0
        workers = None
        if args.jobs > 1:
            workers = Workers(names, args)
            res["warm_up"] = workers.wait("triton", max(budget.left() - 120, 0.6 * budget.left()))
            print(f"warm-up: {res['warm_up']['jobs']} workers done at {budget.elapsed():.0f} s (logs in {workers.tmp})"
                  + (f", killed {res['warm_up']['killed']}" if "killed" in res["warm_up"] else ""), flush=True)  # fmt: skip
        if not dry:
            bw = copy_bandwidth(dev)
            npx = h * w
            res["roofline"] = {
                "copy_GBps": bw / 1e9,
                # the floor: read c, n, x and write c once per level (48 B per pixel)
                "floor_48B_ms": args.levels * npx * 48 / bw * 1e3,
                # what the interleaved path moves: pack (read 36 B, write 48 B), per level read
                # 16 + 32 B and write 16 B, the last level's 12 B output instead of 16
                "floor_interleaved_ms": npx * (84 + args.levels * 64 - 4) / bw * 1e3,
            }
            print(f"copy bandwidth {bw / 1e9:.0f} GB/s; floor {res['roofline']['floor_48B_ms']:.3f} ms (48 B/px/level), "
                  f"{res['roofline']['floor_interleaved_ms']:.3f} ms for the interleaved working set", flush=True)  # fmt: skip

        # ---------------------------------------------------------------- A
        print(f"\n## A. fused variants ({len(names)}), error vs torch fp32 (random wide φ / scene + albedo), ms", flush=True)
        data = ((cr, nr, xr), ref_random, scene, ref_scene)
        rows = stage_variants(names, data, dev, args, budget, res)
        good = sorted((r for r in rows if r.get("ok")), key=lambda r: r["kernels_ms"])
        if "fatal" in res:
            print(f"\nCUDA context lost ({res['fatal']}); stopping.")
            return 2
        # ---------------------------------------------------------------- B
        edge_names = [r["variant"] for r in good[: args.edge_top]]
        if T.DEFAULT_VARIANT.name not in edge_names and T.DEFAULT_VARIANT.name in names:
            edge_names.append(T.DEFAULT_VARIANT.name)
        print(f"\n## B. edge suite for {', '.join(edge_names) or 'nothing (no correct variant)'}", flush=True)
        edges = stage_edges(edge_names, dev, args, budget, res)
        if "fatal" in res:
            print(f"\nCUDA context lost ({res['fatal']}); stopping.")
            return 2
        best_row = next((r for r in good if edges.get(r["variant"], {}).get("ok")), None)
        best = best_row["variant"] if best_row else None
        res["best_variant"] = best
        # ---------------------------------------------------------------- C, D
        if best:
            print(f"\n## C. ms per level 0 … {args.max_level} ({h}x{w}), best variant {best}", flush=True)
            lv = stage_levels(best, cr, nr, xr, dev, args, budget, res)
            if "fatal" in res:
                print(f"\nCUDA context lost ({res['fatal']}); stopping.")
                return 2
            if not dry:
                print("\n## D. CUDA graph of one call's launches", flush=True)
                stage_graph(best, cr, nr, xr, dev, args, res)
                with T.use_variant(best), torch.no_grad():
                    res["best_call_nowarn_ms"] = med(lambda: atrous(cr, nr, xr, levels=args.levels, backend="triton", warn_nonfinite=False), dev, args)
                print(f"  {best}: atrous(..., warn_nonfinite=False) {res['best_call_nowarn_ms']:.3f} ms per call (no host sync)", flush=True)
        else:
            lv = {}
        # ---------------------------------------------------------------- E, F
        print("\n## E. torch path", flush=True)
        if workers is not None and not args.skip_compile:
            res["warm_up"] = workers.wait("compile", budget.left() - args.compile_s / 2)
        stage_torch(cr, nr, xr, ref_plain, dev, args, budget, res)
        print("\n## F. guide precision (torch path, scene + albedo)", flush=True)
        stage_guides(scene, dev, res)

        # ---------------------------------------------------------------- summary
        print(f"\n## summary ({h}x{w}, L={args.levels}, median of {args.repeats}, {budget.elapsed():.0f} s)")
        print(f"{'variant':22} {'ok':>5} {'max rel err':>11} {'call ms':>9} {'kernels ms':>10} {'regs':>5} {'spills':>6}")
        for r in sorted(rows, key=lambda r: r.get("kernels_ms", math.inf)):
            err = max(r.get("err_random", math.nan), r.get("err_scene", math.nan))
            print(f"{r['variant']:22} {r.get('ok')!s:>5} {err:11.1e} {r.get('call_ms', math.nan):9.3f} {r.get('kernels_ms', math.nan):10.3f} "
                  f"{r.get('n_regs')!s:>5} {r.get('n_spills')!s:>6} {r.get('error', '')}")  # fmt: skip
        verdict = {}
        if best_row:
            verdict["fused_call_ms"] = best_row["call_ms"]
            verdict["fused_kernels_ms"] = best_row["kernels_ms"]
            verdict["fused_ok"] = best_row["call_ms"] <= TARGET_FUSED_MS
            graph_ms = res.get("cuda_graph", {}).get("graph_ms")
            if graph_ms is not None:  # the same kernels replayed through atrous_graph
                verdict["fused_graph_ms"] = graph_ms
                verdict["fused_graph_ok"] = graph_ms <= TARGET_FUSED_MS
            growth = [v["growth"] for v in lv.values() if "growth" in v]
            verdict["best_growth"] = min(growth) if growth else None
            verdict["growth_ok"] = bool(growth) and min(growth) <= TARGET_GROWTH
        t = res.get("torch_path", {})
        comp = t.get("compile", {})
        torch_ms = [m for m in (t.get("eager_ms"), comp.get("ms") if not comp.get("fell_back") else None) if m is not None]
        verdict["torch_best_ms"] = min(torch_ms) if torch_ms else None
        verdict["torch_ok"] = bool(torch_ms) and min(torch_ms) <= TARGET_TORCH_MS
        res["verdict"] = verdict
        print(f"\nbest fused variant: {best}  -> set torchpt/denoise/triton_atrous.py DEFAULT_VARIANT = Variant.parse({best!r})" if best else "\nno fused variant passed")
        for k, v in verdict.items():
            print(f"  {k}: {v}")
        failed_checks = [r["variant"] for r in rows if r.get("ok") is False] + [k for k, e in res.get("edge_suite", {}).items() if e.get("ok") is False]
        res["failed_checks"] = failed_checks
        if failed_checks:
            print(f"  failed checks: {', '.join(failed_checks)}")
        all_ok = best is not None and not failed_checks and all(verdict.get(k) for k in ("fused_ok", "growth_ok", "torch_ok"))
        return 0 if all_ok else 2
    except Exception as e:  # noqa: BLE001 - keep what was measured
        res["error"] = short(e)
        traceback.print_exc()
        return 2
    finally:
        write()
        print(f"wrote {args.out} ({budget.elapsed():.0f} s)")


if __name__ == "__main__":
    raise SystemExit(main())
