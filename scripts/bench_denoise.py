#!/usr/bin/env python
"""Benchmark of torchpt.denoise (not a timed test).

Reports, for the chosen device:
  * ms per call at 256², 1920×1080 and 3840×2160 for L = 1 … 8 (torch path; Triton too on CUDA);
  * ms per level for levels 0 … 7 at 1080p (does the time grow with the step width?);
  * kornia.filters.joint_bilateral_blur as a peer (5×5 and 9×9 windows);
  * the roofline floor (bytes and exps per pixel per level vs measured copy bandwidth)
    and the fraction of it reached (CUDA);
  * PSNR / relMSE against a clean reference, on a procedural scene-like G-buffer or on
    EXRs passed with --color/--normal/--position/--reference [--albedo] [--variance].
Writes ``<out>/bench_denoise_<device>.json`` and, if matplotlib imports, a plot PNG.

Examples::

    python scripts/bench_denoise.py --device cpu --quick --out bench_out
    python scripts/bench_denoise.py --device cuda --quick --out bench_out     # < 3 min on an H100
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchpt.denoise import atrous, filter_size_for_levels  # noqa: E402
from torchpt.denoise import functional as Fn  # noqa: E402
from torchpt.denoise import triton_atrous  # noqa: E402
from torchpt.io.atomic import atomic_path, write_text_atomic  # noqa: E402

SIZES = {"256": (256, 256), "1080p": (1080, 1920), "4k": (2160, 3840)}
# H100 SXM nominal exp rate: 132 SMs × 16 MUFU ex2/clk × 1.98 GHz.
H100_EXP_PER_S = 132 * 16 * 1.98e9


# ---------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------


def synth_scene(h: int, w: int, spp: int = 4, seed: int = 0):
    """Procedural Cornell-box-like G-buffer with a known-variance Monte-Carlo-like noise.

    Regions: back wall, left/right walls, floor (checker albedo) and a sphere, each with its
    own normal and world positions in a 10-unit box, so normals and positions have step
    edges. The clean radiance is albedo × smooth Lambert shading. The noisy colour is the
    mean of ``spp`` exponential samples of the clean value, so per pixel Var = clean²/spp.

    Returns dict of H×W×3 float32 arrays: color, reference, normal, position, albedo and
    H×W×1 variance.
    """
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    n = np.zeros((h, w, 3), np.float32)
    x = np.zeros((h, w, 3), np.float32)
    alb = np.zeros((h, w, 3), np.float32)
    # camera looks down -z into a box [-5,5]^3; back wall at z=-5
    back = np.ones((h, w), bool)
    n[..., 2] = 1.0
    x[..., 0], x[..., 1], x[..., 2] = (u - 0.5) * 10, (0.5 - v) * 10, -5.0
    alb[:] = (0.75, 0.75, 0.75)
    left = u < 0.15
    right = u > 0.85
    floor = (v > 0.8) & ~left & ~right
    for m, nn_, col in ((left, (1, 0, 0), (0.63, 0.06, 0.05)), (right, (-1, 0, 0), (0.14, 0.45, 0.09))):
        n[m] = nn_
        alb[m] = col
        x[m, 0] = -5.0 if nn_[0] > 0 else 5.0
        x[m, 2] = -5.0 + (np.abs(u[m] - 0.5) - 0.35) / 0.15 * 10  # wall recedes towards the back
    n[floor] = (0, 1, 0)
    x[floor, 1] = -5.0
    x[floor, 2] = -5.0 + (v[floor] - 0.8) / 0.2 * 10
    checker = ((np.floor(u * 24) + np.floor(v * 40)) % 2).astype(np.float32)
    alb[floor] = np.stack([0.2 + 0.6 * checker[floor]] * 3, -1)
    # sphere
    cx, cy, r = 0.55, 0.6, 0.18
    dx, dy = (u - cx) * w / min(h, w), (v - cy) * h / min(h, w)
    inside = dx**2 + dy**2 < r**2
    dz = np.sqrt(np.clip(r**2 - dx**2 - dy**2, 0, None))
    sn = np.stack([dx, -dy, dz], -1) / r
    n[inside] = sn[inside]
    x[inside] = np.stack([(cx - 0.5) * 10 + dx * 10, (0.5 - cy) * 10 - dy * 10, -1.0 + dz * 10], -1)[inside]
    alb[inside] = (0.9, 0.8, 0.3)
    back &= ~(left | right | floor | inside)
    light = np.array([0.3, 0.8, 0.5], np.float32)
    light /= np.linalg.norm(light)
    shade = 0.15 + 1.2 * np.clip((n * light).sum(-1), 0, None)
    falloff = 1.0 / (1.0 + 0.02 * ((x - np.array([0, 5, -2])) ** 2).sum(-1))
    clean = (alb * (shade * falloff * 2.5)[..., None]).astype(np.float32)
    noisy = clean * rng.gamma(spp, 1.0 / spp, size=clean.shape).astype(np.float32)
    var = (clean**2 / spp).mean(-1, keepdims=True).astype(np.float32)
    return {"color": noisy, "reference": clean, "normal": n, "position": x, "albedo": alb, "variance": var}


def load_exrs(args):
    from torchpt.io.images import read_image

    d = {k: read_image(getattr(args, k))[..., :3] for k in ("color", "normal", "position", "reference")}
    for k in ("albedo", "variance"):
        if getattr(args, k):
            d[k] = read_image(getattr(args, k))
    return d


def to_t(a, device):
    return torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).unsqueeze(0).to(device)


def random_gbuffer(h, w, device, seed=0):
    g = torch.Generator(device="cpu").manual_seed(seed)
    c = torch.rand(1, 3, h, w, generator=g).to(device)
    n = torch.nn.functional.normalize(torch.randn(1, 3, h, w, generator=g), dim=1).to(device)
    x = (torch.rand(1, 3, h, w, generator=g) * 10).to(device)
    return c, n, x


# ---------------------------------------------------------------------------------------
# timing
# ---------------------------------------------------------------------------------------


def timeit(fn, device, warmup=2, repeats=5):
    """Median wall time of ``fn`` in ms (CUDA events on GPU)."""
    for _ in range(warmup):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
        ts = []
        for _ in range(repeats):
            a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            fn()
            b.record()
            torch.cuda.synchronize()
            ts.append(a.elapsed_time(b))
        return statistics.median(ts)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def copy_bandwidth(device) -> float:
    """Measured device copy bandwidth in bytes/s (read + write counted)."""
    n = (1 << 28) if device.type == "cuda" else (1 << 25)  # 1 GiB / 128 MiB of float32
    src = torch.empty(n, device=device, dtype=torch.float32).fill_(1.0)
    dst = torch.empty_like(src)
    ms = timeit(lambda: dst.copy_(src), device, warmup=3, repeats=10)
    return 2 * n * 4 / (ms * 1e-3)


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


# ---------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--quick", action="store_true", help="fewer sizes/levels/repeats (CUDA: < 3 min total)")
    p.add_argument("--out", default="bench_out", help="output folder for JSON and plot")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--color")
    p.add_argument("--normal")
    p.add_argument("--position")
    p.add_argument("--reference")
    p.add_argument("--albedo")
    p.add_argument("--variance")
    p.add_argument("--skip-kornia", action="store_true")
    p.add_argument("--skip-4k", action="store_true")
    p.add_argument("--compile", action="store_true", help="also time torch.compile (inductor) of the torch path, 1080p L=5")
    args = p.parse_args(argv)

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    if cuda and not torch.cuda.is_available():
        print("CUDA not available", file=sys.stderr)
        return 1
    have_triton = cuda and triton_atrous.available()
    reps = args.repeats or (3 if args.quick else (10 if cuda else 3))
    warm = 2 if cuda else 1
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    res: dict = {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.executable).name] + sys.argv),
        "device": torch.cuda.get_device_name(device) if cuda else f"{platform.processor() or platform.machine()} ({os.cpu_count()} cores, {torch.get_num_threads()} threads)",
        "torch": torch.__version__,
        "triton": have_triton,
        "quick": args.quick,
        "calls": [],
        "per_level": [],
        "kornia": [],
    }
    print(f"# bench_denoise on {res['device']}  torch {torch.__version__}  triton={have_triton}")

    # -------------------------------- ms per call ------------------------------------
    if cuda:
        plan = {"256": range(1, 9), "1080p": range(1, 9), "4k": range(1, 9)}
    elif args.quick:
        plan = {"256": range(1, 9), "1080p": [5]}
    else:
        plan = {"256": range(1, 9), "1080p": range(1, 9), "4k": [5]}
    if args.skip_4k:
        plan.pop("4k", None)
    backends = ["torch"] + (["triton"] if have_triton else [])
    print("\n## ms per call (fp32 colour/normal/position, B=1)")
    print(f"{'size':>6} {'L':>2} {'F':>5} " + " ".join(f"{b:>10}" for b in backends))
    for name, levels in plan.items():
        h, w = SIZES[name]
        c, n, x = random_gbuffer(h, w, device)
        for L in levels:
            row = {"size": name, "H": h, "W": w, "levels": L, "filter_size": filter_size_for_levels(L)}
            with torch.no_grad():
                for b in backends:
                    r = reps if not (name == "4k" and not cuda) else 1
                    row[f"{b}_ms"] = timeit(lambda: atrous(c, n, x, levels=L, backend=b), device, warm, r)
            res["calls"].append(row)
            print(f"{name:>6} {L:>2} {row['filter_size']:>5} " + " ".join(f"{row[b + '_ms']:>10.3f}" for b in backends))
        del c, n, x
    if have_triton:
        # a few variants of the fused path (scripts/check_denoise_fast_cuda.py sweeps more)
        h, w = SIZES["1080p"]
        c, n, x = random_gbuffer(h, w, device)
        res["triton_variants_1080p_L5"] = {}
        default = triton_atrous.DEFAULT_VARIANT.name
        print(f"\n## Triton variants, 1080p L=5 (default {default})")
        for name in dict.fromkeys((default, "pl-16x32w4", "pl-8x32w4", "il-vec-8x32w4-dyn", "il-vec-8x32w8")):
            with triton_atrous.use_variant(name), torch.no_grad():
                ms = timeit(lambda: atrous(c, n, x, levels=5, backend="triton"), device, warm, reps)
            res["triton_variants_1080p_L5"][name] = ms
            print(f"{name:>20}: {ms:.3f} ms")
        del c, n, x
    if args.compile:
        h, w = SIZES["1080p"]
        c, n, x = random_gbuffer(h, w, device)
        t0 = time.perf_counter()
        fn = torch.compile(lambda c, n, x: atrous(c, n, x, levels=5, backend="torch"))
        with torch.no_grad():
            fn(c, n, x)
            compile_s = time.perf_counter() - t0
            ms = timeit(lambda: fn(c, n, x), device, warm, reps)
        res["compiled_torch_1080p_L5_ms"] = ms
        res["compile_seconds"] = compile_s
        print(f" 1080p  5   125  torch.compile(inductor): {ms:.3f} ms (compile {compile_s:.1f} s)")
        del c, n, x
    if not cuda:
        res["peak_rss_gb"] = peak_rss_gb()
        print(f"peak RSS so far: {res['peak_rss_gb']:.2f} GB")

    # -------------------------------- per level --------------------------------------
    h, w = SIZES["1080p"]
    c, n, x = random_gbuffer(h, w, device)
    print("\n## ms per level at 1080p (level i has step 2^i)")
    print(f"{'level':>5} {'step':>5} " + " ".join(f"{b:>10}" for b in backends))
    if have_triton:
        coef = triton_atrous.coefficients(Fn.DEFAULT_PHI_COLOR, Fn.DEFAULT_PHI_NORMAL, Fn.DEFAULT_PHI_POSITION, 0.5, 8, device)
        tv = triton_atrous.DEFAULT_VARIANT
        cw, gw, _ = triton_atrous.pack(c, n, x, None, coef, 1e-3, tv.layout, False)
        wk = triton_atrous.partner(cw)
    lvl_levels = range(8) if (cuda or not args.quick) else [0, 3, 7]
    for i in lvl_levels:
        s = 2**i
        row = {"level": i, "step": s}
        with torch.no_grad():
            # the no-grad eager level the torch path runs (floats on CPU, 0-d tensors on CUDA)
            sc = ((Fn.DEFAULT_PHI_COLOR * 0.5**i) ** -0.5, Fn.DEFAULT_PHI_NORMAL**-0.5 / s, Fn.DEFAULT_PHI_POSITION**-0.5)
            if cuda:
                sc = tuple(torch.tensor(v, device=device) for v in sc)
            ws = {"max_pad": 2 * s}
            row["torch_ms"] = timeit(lambda: Fn._level_nograd(c, n, x, s, sc, ws), device, warm, reps)
            if have_triton:
                row["triton_ms"] = timeit(lambda: triton_atrous.run_level(tv, cw, gw, coef, i, mask=False, work=wk), device, warm, reps)
        res["per_level"].append(row)
        print(f"{i:>5} {s:>5} " + " ".join(f"{row[b + '_ms']:>10.3f}" for b in backends if b + "_ms" in row))
    for b in backends:
        ts = [r[b + "_ms"] for r in res["per_level"] if b + "_ms" in r]
        if ts:
            res[f"{b}_level_growth_0_to_7"] = ts[-1] / ts[0]
            print(f"{b}: last/first level time = {ts[-1] / ts[0]:.2f}x (target <= 1.5x)")

    # -------------------------------- roofline ---------------------------------------
    bytes_px_level = (3 + 3 + 3 + 3) * 4  # read c, n, x once + write c, fp32
    exps_px_level = 25
    print("\n## roofline (per pixel per level: %d B DRAM, %d exp)" % (bytes_px_level, exps_px_level))
    bw = copy_bandwidth(device)
    res["copy_bandwidth_GBps"] = bw / 1e9
    npx = h * w
    floor_mem = 5 * npx * bytes_px_level / bw * 1e3
    floor_exp = 5 * npx * exps_px_level / H100_EXP_PER_S * 1e3 if cuda else float("nan")
    floor = max(floor_mem, floor_exp) if cuda else floor_mem
    res["roofline"] = {
        "bytes_per_px_level": bytes_px_level,
        "exps_per_px_level": exps_px_level,
        "copy_bandwidth_GBps": bw / 1e9,
        "floor_ms_1080p_L5_memory": floor_mem,
        "floor_ms_1080p_L5_exp": floor_exp,
        "floor_ms_1080p_L5": floor,
    }
    print(f"copy bandwidth {bw / 1e9:.0f} GB/s -> memory floor {floor_mem:.4f} ms, exp floor {floor_exp:.4f} ms (1080p, L=5)")
    for b in backends:
        got = [r[b + "_ms"] for r in res["calls"] if r["size"] == "1080p" and r["levels"] == 5]
        if got:
            res["roofline"][f"{b}_ms_1080p_L5"] = got[0]
            res["roofline"][f"{b}_fraction_of_floor"] = floor / got[0]
            print(f"{b}: {got[0]:.3f} ms = {100 * floor / got[0]:.1f}% of the floor")

    if have_triton:
        # kernels alone (no input checks, no coefficient table, no non-finite count + sync)
        with torch.no_grad():
            coef5 = triton_atrous.coefficients(Fn.DEFAULT_PHI_COLOR, Fn.DEFAULT_PHI_NORMAL, Fn.DEFAULT_PHI_POSITION, 0.5, 5, device)
            ms_k = timeit(lambda: triton_atrous.atrous_fused(c, n, x, None, coef5, albedo_eps=1e-3, count=False), device, warm, reps)
        res["roofline"]["triton_kernels_only_ms_1080p_L5"] = ms_k
        res["roofline"]["triton_kernels_only_fraction_of_floor"] = floor / ms_k
        print(f"triton kernels only: {ms_k:.3f} ms = {100 * floor / ms_k:.1f}% of the floor")

    # -------------------------------- kornia peer ------------------------------------
    if not args.skip_kornia:
        try:
            import kornia

            print("\n## kornia.filters.joint_bilateral_blur (guidance = normal), ms per call")
            ks = (5, 9) if (cuda or not args.quick) else (5,)
            for name in ("256", "1080p"):
                hh, ww = SIZES[name]
                c2, n2, _ = random_gbuffer(hh, ww, device)
                for k in ks:
                    est = hh * ww * 3 * k * k * 4 * 4  # unfold of input + guidance + temporaries
                    if not cuda and est > 6e9:
                        continue
                    with torch.no_grad():
                        ms = timeit(lambda: kornia.filters.joint_bilateral_blur(c2, n2, (k, k), 0.1, (k / 3, k / 3)), device, 1, max(1, reps // 2 if not cuda else reps))
                    res["kornia"].append({"size": name, "kernel": k, "ms": ms})
                    print(f"{name:>6} {k}x{k}: {ms:.3f} ms")
        except Exception as e:  # peer is informative only
            print(f"kornia peer skipped: {e!r}")

    # -------------------------------- quality ----------------------------------------
    print("\n## quality vs reference")
    if args.color:
        data = load_exrs(args)
        res["quality_source"] = args.color
    else:
        data = synth_scene(256 if args.quick else 512, 256 if args.quick else 512)
        res["quality_source"] = "synthetic (scripts/bench_denoise.py:synth_scene, spp=4)"
    ref = data["reference"].astype(np.float64)

    def metrics(img):
        img = img.astype(np.float64)
        mse = float(((img - ref) ** 2).mean())
        peak = float(np.percentile(ref, 99.9)) or 1.0
        psnr = 10 * math.log10(peak**2 / max(mse, 1e-20))
        relmse = float((((img - ref) ** 2) / (ref**2 + 1e-2)).mean())
        return {"psnr_db": psnr, "relmse": relmse}

    c, n, x = (to_t(data[k], device) for k in ("color", "normal", "position"))
    a = to_t(data["albedo"], device) if "albedo" in data else None
    v = to_t(data["variance"], device) if "variance" in data else None
    variants = {"noisy": None, "atrous L=5": {}}
    if a is not None:
        variants["atrous L=5 + albedo"] = {"albedo": a}
    if v is not None:
        variants["atrous L=5 + variance"] = {"variance": v}
        if a is not None:
            variants["atrous L=5 + albedo + variance"] = {"albedo": a, "variance": v}
    res["quality"] = {}
    for label, kw in variants.items():
        if kw is None:
            img = data["color"]
        else:
            with torch.no_grad():
                img = atrous(c, n, x, levels=5, **kw)[0].permute(1, 2, 0).cpu().numpy()
        m = metrics(img)
        res["quality"][label] = m
        print(f"{label:>32}: PSNR {m['psnr_db']:6.2f} dB   relMSE {m['relmse']:.5f}")

    # -------------------------------- outputs ----------------------------------------
    js = out_dir / f"bench_denoise_{device.type}.json"
    write_text_atomic(js, json.dumps(res, indent=2))
    print(f"\nwrote {js}")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        for name in plan:
            for b in backends:
                rows = [r for r in res["calls"] if r["size"] == name]
                ax[0].plot([r["filter_size"] for r in rows], [r[b + "_ms"] for r in rows], "o-", label=f"{b} {name}")
        ax[0].set_xscale("log")
        ax[0].set_yscale("log")
        ax[0].set_xlabel("filter size (px)")
        ax[0].set_ylabel("ms per call")
        ax[0].legend(fontsize=7)
        for b in backends:
            rows = [r for r in res["calls"] if r["levels"] == 5]
            ax[1].plot([r["H"] * r["W"] for r in rows], [r[b + "_ms"] for r in rows], "o-", label=f"{b} L=5")
        ax[1].set_xscale("log")
        ax[1].set_yscale("log")
        ax[1].set_xlabel("pixels")
        ax[1].set_ylabel("ms per call")
        ax[1].legend(fontsize=7)
        fig.suptitle(f"torchpt.denoise on {res['device']}")
        fig.tight_layout()
        png = out_dir / f"bench_denoise_{device.type}.png"
        with atomic_path(png) as tmp:
            fig.savefig(tmp, dpi=120)
        print(f"wrote {png}")
    except ImportError:
        print("matplotlib not importable: plot skipped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
