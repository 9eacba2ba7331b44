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

Autograd runs only where its memory, extrapolated linearly from its first two points,
fits 60 % of the memory available. Mitsuba runs with ``--mitsuba`` where ``import
mitsuba`` works (variant cuda_ad_rgb on CUDA, llvm_ad_rgb on the CPU), else it is
skipped with a note. Its scene comes from torchpt.bench.mitsuba_export, with the
``path`` integrator replaced by ``prb`` at the same depth and no Russian roulette, and
every diffuse reflectance differentiated.

    python scripts/bench_gradients.py --device cpu --resolution 64 --out bench_gradients_cpu.json
    python scripts/bench_gradients.py --device cuda --resolution 256 --mitsuba --out bench_gradients_cuda.json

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


def _torch_step(scene, spp: int, seed: int, mode: str, device: str) -> float:
    import torch
    import torchpt
    from torchpt.config import RenderSettings

    _sync(device)
    t0 = time.perf_counter()
    if mode == "forward":
        with torch.no_grad():
            torchpt.render(scene, spp=spp, seed=seed)
    else:
        leaf = scene.materials.base_color.detach().clone().requires_grad_(True)
        scene.materials.base_color = leaf
        r = torchpt.render(scene, spp=spp, seed=seed, settings=RenderSettings(gradients=mode))
        r.color.square().mean().backward()
        assert leaf.grad is not None and bool(torch.isfinite(leaf.grad).all())
    _sync(device)
    return time.perf_counter() - t0


def _mitsuba_scene(scene, spp: int, device: str):
    import mitsuba as mi

    from torchpt.bench.mitsuba_export import to_mitsuba_dict

    mi.set_variant("cuda_ad_rgb" if device.startswith("cuda") else "llvm_ad_rgb")
    d = to_mitsuba_dict(scene, spp=spp)
    depth = int(scene.max_depth)
    d["integrator"] = {"type": "prb", "max_depth": depth, "rr_depth": depth + 1, "hide_emitters": False}
    ms = mi.load_dict(d)
    params = mi.traverse(ms)
    keys = [k for k in params.keys() if k.endswith("reflectance.value")]
    return ms, params, keys


def _mitsuba_step(ms, params, keys, spp: int, seed: int) -> float:
    import drjit as dr
    import mitsuba as mi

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


def run_point(mode: str, spp: int, resolution: int, device: str) -> dict:
    """One measurement in this process (the child side)."""
    import torch

    scene = _scene(resolution, device)
    cuda = device.startswith("cuda")
    if mode == "mitsuba":
        ms, params, keys = _mitsuba_scene(scene, spp, device)
        _mitsuba_step(ms, params, keys, spp, 12345)  # the same spp: its kernels are compiled for it
        seconds = _mitsuba_step(ms, params, keys, spp, 7)
        return {"seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "params": len(keys)}
    _torch_step(scene, 1, 12345, mode, device)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    seconds = _torch_step(scene, spp, 7, mode, device)
    out = {"seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if cuda:
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


def _child(mode: str, spp: int, args) -> dict:
    cmd = [sys.executable, __file__, "--point", mode, str(spp), "--resolution", str(args.resolution),
           "--device", args.device]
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
    ap.add_argument("--no-autograd", action="store_true")
    ap.add_argument("--timeout", type=float, default=1800)
    ap.add_argument("--out", default=None, help="JSON file")
    ap.add_argument("--point", nargs=2, metavar=("MODE", "SPP"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.point:
        print(json.dumps(run_point(args.point[0], int(args.point[1]), args.resolution, args.device)))
        return

    from torchpt.bench.error import machine_info

    spps = [int(s) for s in args.spp.split(",")]
    notes: list[str] = []
    modes = ["forward", "replay"] + ([] if args.no_autograd else ["autograd"])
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
            row[mode] = _child(mode, spp, args)
            if mode == "autograd" and "error" not in row[mode]:
                auto.append((spp, row[mode].get("cuda_peak_mb", row[mode]["peak_rss_mb"])))
        rows.append(row)
        _print_row(row, modes, header=len(rows) == 1)
    doc = {"machine": machine_info(args.device), "resolution": args.resolution, "scene": "cornell",
           "command": " ".join([Path(sys.executable).name] + sys.argv), "load_before": load_before,
           "load_after": os.getloadavg(), "notes": notes, "rows": rows}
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


def _print_row(row: dict, modes: list[str], header: bool) -> None:
    cols = ["spp", "fwd s", "replay s", "replay/fwd", "replay RSS MB", "replay CUDA MB"]
    if "autograd" in modes:
        cols += ["autograd s", "autograd RSS MB", "autograd CUDA MB"]
    if "mitsuba" in modes:
        cols += ["prb s"]
    if header:
        print(" | ".join(cols))
    f, r = row.get("forward"), row.get("replay")
    ratio = "-" if not f or not r or "seconds" not in f or "seconds" not in r else f"{r['seconds'] / f['seconds']:.2f}"
    vals = [str(row["spp"]), _fmt(f, "seconds"), _fmt(r, "seconds", ".2f"), ratio, _fmt(r, "peak_rss_mb", ".0f"),
            _fmt(r, "cuda_peak_mb", ".0f")]
    if "autograd" in modes:
        a = row.get("autograd")
        vals += [_fmt(a, "seconds"), _fmt(a, "peak_rss_mb", ".0f"), _fmt(a, "cuda_peak_mb", ".0f")]
    if "mitsuba" in modes:
        vals += [_fmt(row.get("mitsuba"), "seconds", ".3f")]
    print(" | ".join(vals), flush=True)


if __name__ == "__main__":
    main()
