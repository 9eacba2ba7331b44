#!/usr/bin/env python
"""Where one batch's time goes: host dispatch, synchronisations, or device kernels.

    python scripts/profile_trace.py --device cuda --scene cornell --integrator nee --paths 65536

Traces one warm batch under ``torch.profiler`` and prints: wall time, the summed
device-kernel time, the number of kernels and of host<->device synchronisations, and
the operators with the most host time. Writes ``<out>/profile_<integrator>.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torchpt  # noqa: E402
from torchpt.config import RenderSettings  # noqa: E402
from torchpt.integrator import PathTracer  # noqa: E402
from torchpt.io.atomic import write_text_atomic  # noqa: E402
from torchpt.options import TracerOptions  # noqa: E402

sys.path.insert(0, str(ROOT / "scripts"))
from count_ops import VIEWS  # noqa: E402  (the same count as scripts/count_ops.py)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--scene", default="cornell")
    ap.add_argument("--integrator", default="nee")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--paths", type=int, default=65536, help="paths in the batch (pixels x samples)")
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--dynamic", choices=("true", "auto"), default="true",
                    help="with --compile: torch.compile's dynamic=True (every dimension symbolic) or "
                         "None ('auto': only the dimensions that change, after a second compile)")
    ap.add_argument("--masked-shadows", type=int, choices=(0, 1), default=None,
                    help="force shadow rays masked (1) or compacted (0); default: the device's choice")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--stages", action="store_true",
                    help="also time each stage (intersect, route, shade, shadow, compact) of one more batch, "
                         "synchronising around each: on a device-bound batch this is where the kernel time goes")
    ap.add_argument("--out", default="bench_out")
    args = ap.parse_args()

    dev = torch.device(args.device)
    scene = torchpt.load_scene(args.scene)
    scene.camera.width = scene.camera.height = args.resolution
    scene = scene.to(dev)
    tracer_options = TracerOptions(compile_dynamic=True if args.dynamic == "true" else None,
                                   masked_shadows=None if args.masked_shadows is None else bool(args.masked_shadows))
    tracer = PathTracer(scene, RenderSettings(max_depth=args.depth, integrator=args.integrator, compile=args.compile,
                                              tracer=tracer_options))
    hw = args.resolution**2
    idx = torch.arange(args.paths, device=dev)
    pixel, sample = idx % hw, idx // hw

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    for _ in range(3):  # warm-up (and compile)
        tracer.trace(pixel, sample, holds_sample0=True)
    sync()
    walls = []
    for _ in range(5):
        t0 = time.perf_counter()
        tracer.trace(pixel, sample, holds_sample0=True)
        sync()
        walls.append(time.perf_counter() - t0)
    wall = sorted(walls)[2]

    acts = [torch.profiler.ProfilerActivity.CPU] + ([torch.profiler.ProfilerActivity.CUDA] if dev.type == "cuda" else [])
    with torch.profiler.profile(activities=acts) as prof:
        tracer.trace(pixel, sample, holds_sample0=True)
        sync()
    events = prof.events()
    kernels = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA]
    kernel_us = sum(e.device_time for e in kernels) if kernels else 0.0
    sync_names = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaMemcpyAsync", "cudaMemcpy")
    syncs = {n: sum(1 for e in events if e.name == n) for n in sync_names}
    launches = sum(1 for e in events if e.name in ("cudaLaunchKernel", "cuLaunchKernel", "cudaLaunchKernelExC"))
    aten = [e for e in events if e.name.startswith("aten::") and e.name not in VIEWS
            and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))]
    # host time outside any operator: the Python of the stages (record_function self time)
    stage_self = sum(e.self_cpu_time_total for e in events if not e.name.startswith(("aten::", "cuda", "cu")))
    print(f"{args.scene} {args.integrator}{' compile (dynamic ' + args.dynamic + ')' if args.compile else ''}"
          f"{' masked shadows' if tracer.masked_shadows else ''}: {args.paths} paths, depth {args.depth}, "
          f"device {torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'cpu'}")
    print(f"wall (median of 5, unprofiled): {wall * 1e3:.1f} ms")
    print(f"device kernels: {len(kernels)}, summed kernel time {kernel_us / 1e3:.1f} ms; launches {launches}; "
          f"top-level aten ops other than views {len(aten)}; host time outside operators {stage_self / 1e3:.1f} ms")
    print("sync-ish calls: " + ", ".join(f"{k} {v}" for k, v in syncs.items()))
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.top)
    print(table)
    stages = {}
    if dev.type == "cuda":  # a large batch is bound by its kernels: the ones that take longest
        print(prof.key_averages().table(sort_by="self_device_time_total", row_limit=args.top))
    if args.stages:
        staged = PathTracer(scene, RenderSettings(max_depth=args.depth, integrator=args.integrator,
                                                  compile=args.compile, tracer=tracer_options), profile_stages=True)
        staged.trace(pixel, sample, holds_sample0=True)  # warm (compiled graphs are per tracer)
        staged.timer.seconds.clear()
        sync()
        t0 = time.perf_counter()
        staged.trace(pixel, sample, holds_sample0=True)
        sync()
        stages = {k: v * 1e3 for k, v in staged.timer.seconds.items()}
        print(f"stages (one batch, synchronised, {(time.perf_counter() - t0) * 1e3:.1f} ms): "
              + ", ".join(f"{k} {v:.1f} ms" for k, v in stages.items()))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = ("_compile" if args.compile else "") + ("_auto" if args.compile and args.dynamic == "auto" else "") + ("" if args.masked_shadows is None else f"_masked{args.masked_shadows}")
    write_text_atomic(out / f"profile_{args.integrator}{tag}.json", json.dumps({
        "scene": args.scene, "integrator": args.integrator, "compile": args.compile, "dynamic": args.dynamic,
        "masked_shadows": tracer.masked_shadows, "paths": args.paths,
        "wall_ms": wall * 1e3, "kernels": len(kernels), "kernel_ms": kernel_us / 1e3, "launches": launches,
        "top_level_aten_ops": len(aten), "host_outside_ops_ms": stage_self / 1e3, "syncs": syncs,
        "stage_ms": stages}, indent=2))


if __name__ == "__main__":
    main()
