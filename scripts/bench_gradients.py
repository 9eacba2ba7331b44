#!/usr/bin/env python
"""Memory and time of a gradient step: path replay against plain autograd (and, on a
GPU, Mitsuba 3's ``prb`` integrator on the same scene).

A step renders the built-in Cornell box with every material's base colour requiring
grad, takes the loss mean(image²) and backpropagates it. Each point runs in a fresh
process, so its peak RSS (``resource.getrusage``: the process's high-water mark) is its
own; on CUDA the peak of ``torch.cuda.max_memory_allocated`` is reported too. Every
process first takes one step (or render) at 1 spp, so one-time costs (imports, kernel
compiles, Mitsuba's JIT) stay out of the timed step. ``forward`` is the same render
without gradients: the replay's target is a step within 2.5x of it.

The replay rows run once per ``--replay-paths`` value (``render.tracer.replay_paths``,
the most paths in a replayed batch): the default bound keeps a step's peak at a 1-spp
step's; a larger one trades memory for fewer batches.

Autograd runs only where its memory, extrapolated linearly from its first two points,
fits 60 % of the memory available. Mitsuba runs with ``--mitsuba`` where ``import
mitsuba`` works (variant cuda_ad_rgb on CUDA, llvm_ad_rgb on the CPU, or
``--mitsuba-variant``), else it is skipped with a note. Its scene comes from
torchpt.bench.mitsuba_export, with the ``path`` integrator replaced by ``prb`` at the
same depth and no Russian roulette, and every diffuse reflectance differentiated: the
same loss, mean(image²), and one backward into the same parameters as torchpt's. A
variant without autodiff (scalar_rgb) renders the forward only, marked so in the JSON.
``--dry`` runs every branch at 16², 1 and 2 spp, to check the script where the real
sizes would take too long.

    python scripts/bench_gradients.py --device cpu --resolution 64 --out bench_gradients_cpu.json
    python scripts/bench_gradients.py --device cuda --resolution 256 --mitsuba \
        --replay-paths 65536,1048576 --out bench_gradients_cuda.json
    python scripts/bench_gradients.py --dry --mitsuba --mitsuba-variant scalar_rgb

This is a benchmark, not a test: it prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MODES = ("forward", "replay", "autograd", "mitsuba")


def _scene(resolution: int, device: str):
    import torchpt

    scene = torchpt.load_scene("cornell")
    scene.camera.width = scene.camera.height = int(resolution)
    return scene.to(device)


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _torch_step(scene, spp: int, seed: int, mode: str, device: str, replay_paths: int | None = None) -> float:
    import torch
    import torchpt
    from torchpt.config import RenderSettings
    from torchpt.options import TracerOptions

    _sync(device)
    t0 = time.perf_counter()
    if mode == "forward":
        with torch.no_grad():
            torchpt.render(scene, spp=spp, seed=seed)
    else:
        leaf = scene.materials.base_color.detach().clone().requires_grad_(True)
        scene.materials.base_color = leaf
        tracer = TracerOptions() if replay_paths is None else TracerOptions(replay_paths=replay_paths)
        r = torchpt.render(scene, spp=spp, seed=seed, settings=RenderSettings(gradients=mode, tracer=tracer))
        r.color.square().mean().backward()
        assert leaf.grad is not None and bool(torch.isfinite(leaf.grad).all())
    _sync(device)
    return time.perf_counter() - t0


def mitsuba_variant(device: str, variant: str | None = None) -> str:
    return variant or ("cuda_ad_rgb" if device.startswith("cuda") else "llvm_ad_rgb")


def _mitsuba_scene(scene, spp: int, device: str, variant: str | None = None):
    import mitsuba as mi

    from torchpt.bench.mitsuba_export import to_mitsuba_dict

    variant = mitsuba_variant(device, variant)
    mi.set_variant(variant)
    d = to_mitsuba_dict(scene, spp=spp)
    depth = int(scene.max_depth)
    # prb needs an autodiff variant; a scalar one renders the same scene with path.
    kind = "prb" if "_ad_" in variant else "path"
    d["integrator"] = {"type": kind, "max_depth": depth, "rr_depth": depth + 1, "hide_emitters": False}
    ms = mi.load_dict(d)
    params = mi.traverse(ms)
    keys = [k for k in params.keys() if k.endswith("reflectance.value")]
    return ms, params, keys


def _mitsuba_step(ms, params, keys, spp: int, seed: int) -> float:
    import drjit as dr
    import mitsuba as mi

    if "_ad_" not in mi.variant():  # forward only: a scalar variant renders as it goes
        import numpy as np

        t0 = time.perf_counter()
        img = np.asarray(mi.render(ms, spp=spp, seed=seed))
        assert np.isfinite(img).all()
        return time.perf_counter() - t0
    dr.sync_thread()
    t0 = time.perf_counter()
    for k in keys:
        dr.enable_grad(params[k])
    params.update()
    img = mi.render(ms, params, spp=spp, seed=seed)
    flat = img.array  # the tensor's flat storage, in every drjit version
    loss = dr.sum(flat * flat) / dr.width(flat)
    dr.backward(loss)
    grads = [dr.grad(params[k]) for k in keys]
    dr.eval(*grads)
    dr.sync_thread()
    seconds = time.perf_counter() - t0
    for k in keys:
        dr.disable_grad(params[k])
    return seconds


def run_point(mode: str, spp: int, resolution: int, device: str, replay_paths: int | None = None,
              variant: str | None = None) -> dict:
    """One measurement in this process (the child side)."""
    import torch

    scene = _scene(resolution, device)
    cuda = device.startswith("cuda")
    if mode == "mitsuba":
        ms, params, keys = _mitsuba_scene(scene, spp, device, variant)
        _mitsuba_step(ms, params, keys, spp, 12345)  # the same spp: its kernels are compiled for it
        seconds = _mitsuba_step(ms, params, keys, spp, 7)
        import mitsuba as mi

        return {"seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "params": len(keys), "variant": mi.variant(), "backward": "_ad_" in mi.variant()}
    _torch_step(scene, 1, 12345, mode, device, replay_paths)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    seconds = _torch_step(scene, spp, 7, mode, device, replay_paths)
    out = {"seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if replay_paths is not None:
        out["replay_paths"] = replay_paths
    if cuda:
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def _child(mode: str, spp: int, args, replay_paths: int | None = None) -> dict:
    cmd = [sys.executable, __file__, "--point", mode, str(spp), "--resolution", str(args.resolution),
           "--device", args.device]
    if replay_paths is not None:
        cmd += ["--replay-paths", str(replay_paths)]
    if args.mitsuba_variant:
        cmd += ["--mitsuba-variant", args.mitsuba_variant]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or [f"exit {p.returncode}"]
        return {"error": tail[0][:200]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def _available_mb(device: str) -> float:
    if device.startswith("cuda"):
        import torch

        return torch.cuda.get_device_properties(0).total_memory / 2**20
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 1024
    return float("inf")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--resolution", type=int, default=256, help="square image side (the CPU may use less)")
    ap.add_argument("--spp", default="1,4,16,64,256")
    ap.add_argument("--mitsuba", action="store_true", help="also time Mitsuba 3's prb where mitsuba imports")
    ap.add_argument("--mitsuba-variant", default=None, help="default: cuda_ad_rgb on CUDA, llvm_ad_rgb on the CPU")
    ap.add_argument("--replay-paths", default=None,
                    help="comma-separated render.tracer.replay_paths values, a replay row each (default: the default)")
    ap.add_argument("--dry", action="store_true", help="every branch at 16², 1 and 2 spp")
    ap.add_argument("--no-autograd", action="store_true")
    ap.add_argument("--timeout", type=float, default=1800)
    ap.add_argument("--out", default=None, help="JSON file")
    ap.add_argument("--point", nargs=2, metavar=("MODE", "SPP"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.point:
        rp = None if args.replay_paths is None else int(args.replay_paths)
        print(json.dumps(run_point(args.point[0], int(args.point[1]), args.resolution, args.device, rp,
                                   args.mitsuba_variant)))
        return
    if args.dry:
        args.resolution, args.spp, args.timeout = 16, "1,2", min(args.timeout, 300)

    from torchpt.bench.error import machine_info

    spps = [int(s) for s in args.spp.split(",")]
    notes: list[str] = []
    bounds = [None] if args.replay_paths is None else [int(v) for v in args.replay_paths.split(",")]
    replays = [f"replay@{b}" if b is not None else "replay" for b in bounds]
    modes = ["forward", *replays] + ([] if args.no_autograd else ["autograd"])
    if args.mitsuba:
        try:
            import mitsuba  # noqa: F401
            modes.append("mitsuba")
        except ImportError as e:
            notes.append(f"mitsuba skipped: {e}")
    limit = 0.6 * _available_mb(args.device)
    load_before = os.getloadavg()
    rows: list[dict] = []
    auto: list[tuple[int, float]] = []
    for spp in spps:
        row: dict = {"spp": spp}
        for mode in modes:
            if mode == "autograd" and len(auto) >= 2:
                (s1, m1), (s2, m2) = auto[-2], auto[-1]
                predicted = m2 + (m2 - m1) / max(s2 - s1, 1) * (spp - s2)
                if predicted > limit:
                    row[mode] = {"skipped": f"predicted {predicted:.0f} MB > {limit:.0f} MB"}
                    continue
            if mode.startswith("replay@"):
                row[mode] = _child("replay", spp, args, int(mode.split("@")[1]))
            else:
                row[mode] = _child(mode, spp, args)
            if mode == "autograd" and "error" not in row[mode]:
                auto.append((spp, row[mode].get("cuda_peak_mb", row[mode]["peak_rss_mb"])))
        rows.append(row)
        _print_row(row, modes, header=len(rows) == 1)
    doc = {"machine": machine_info(args.device), "resolution": args.resolution, "scene": "cornell",
           "command": " ".join([Path(sys.executable).name] + sys.argv), "load_before": load_before,
           "load_after": os.getloadavg(), "notes": notes, "rows": rows, "summary": summary(rows, modes)}
    for mode, v in doc["summary"].items():
        print(f"{mode}: peak at {spps[-1]} spp / at {spps[0]} spp = {v['peak_over_first']}; "
              f"step / forward = {v['step_over_forward']}")
    print(f"load average before {load_before[0]:.2f}, after {doc['load_after'][0]:.2f}; " + "; ".join(notes))
    if args.out:
        from torchpt.io.atomic import write_text_atomic

        write_text_atomic(Path(args.out), json.dumps(doc, indent=2) + "\n")


def _fmt(point: dict | None, key: str, spec: str = ".2f") -> str:
    if point is None:
        return "-"
    if "error" in point or "skipped" in point:
        return "skip" if "skipped" in point else "fail"
    v = point.get(key)
    return "-" if v is None else format(v, spec)


def _peak(point: dict | None) -> float | None:
    if not point or "seconds" not in point:
        return None
    return point.get("cuda_peak_mb", point.get("peak_rss_mb"))


def summary(rows: list[dict], modes: list[str]) -> dict:
    """Per replay (and autograd) mode: its peak at the largest spp over its peak at the
    first (the target: 1.3 on the GPU), and each step's time over the forward render's
    (the target: 2.5)."""
    out = {}
    for mode in modes:
        if mode in ("forward", "mitsuba"):
            continue
        peaks = [(r["spp"], _peak(r.get(mode))) for r in rows if _peak(r.get(mode)) is not None]
        ratios = {r["spp"]: round(r[mode]["seconds"] / r["forward"]["seconds"], 3) for r in rows
                  if _peak(r.get(mode)) is not None and _peak(r.get("forward")) is not None}
        out[mode] = {"peak_mb": dict(peaks), "step_over_forward": ratios,
                     "peak_over_first": round(peaks[-1][1] / peaks[0][1], 3) if len(peaks) > 1 else None}
    return out


def _print_row(row: dict, modes: list[str], header: bool) -> None:
    cols = ["spp", "fwd s"]
    for mode in modes[1:]:
        if mode == "mitsuba":
            cols += ["mitsuba s"]
        else:
            cols += [f"{mode} s", f"{mode}/fwd", f"{mode} MB"]
    if header:
        print("MB: torch.cuda.max_memory_allocated on CUDA, else peak RSS")
        print(" | ".join(cols))
    f = row.get("forward")
    vals = [str(row["spp"]), _fmt(f, "seconds")]
    for mode in modes[1:]:
        r = row.get(mode)
        if mode == "mitsuba":
            vals += [_fmt(r, "seconds", ".3f") + ("" if not r or r.get("backward", True) else " (fwd only)")]
            continue
        ok = f and r and "seconds" in f and "seconds" in r
        peak = _peak(r)
        vals += [_fmt(r, "seconds"), f"{r['seconds'] / f['seconds']:.2f}" if ok else "-",
                 "-" if peak is None else f"{peak:.0f}"]
    print(" | ".join(vals), flush=True)


if __name__ == "__main__":
    main()
