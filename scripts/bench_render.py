#!/usr/bin/env python
"""Render throughput and time per stage, with material sorting and compaction on/off.

    python scripts/bench_render.py --device cpu --resolution 128 --spp 4
    python scripts/bench_render.py --device cuda --resolution 512 --spp 64

Prints a table and writes ``<out>/bench_render.json``. Stage times are measured
with a device synchronisation around every stage (``profile_stages``), which costs a
little; the ``samples/s`` column comes from a separate run without it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torchpt  # noqa: E402
from torchpt.config import RenderSettings  # noqa: E402
from torchpt.integrator import STAGES  # noqa: E402
from torchpt.io.atomic import write_text_atomic  # noqa: E402

VARIANTS = {
    "sort+compact": {},
    "nosort+compact": {"sort_materials": False},
    "sort+nocompact": {"compact": False},
    "nosort+nocompact": {"sort_materials": False, "compact": False},
}


def default_scenes() -> list[str]:
    scenes = ["cornell", "cornell-spheres"]
    bunny = ROOT.parent / "shared" / "scenes" / "cornell_bunny.txt"
    if bunny.is_file():
        scenes.append(str(bunny))
    return scenes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--resolution", type=int, default=128, help="square image side")
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--scenes", nargs="*", default=None)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--integrator", default="nee")
    ap.add_argument("--out", default="bench_out")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs per variant (median)")
    ap.add_argument("--compile", action="store_true", help="render with compile: true (the warm-up pays the compile)")
    args = ap.parse_args()

    dev = torch.device(args.device)
    rows = []
    for scene_name in args.scenes or default_scenes():
        scene = torchpt.load_scene(scene_name)
        scene.camera.width = scene.camera.height = args.resolution
        scene = scene.to(dev)
        for variant in args.variants:
            settings = RenderSettings(max_depth=args.depth, integrator=args.integrator, compile=args.compile,
                                      **VARIANTS[variant])
            torchpt.render(scene, spp=1, settings=settings)  # warm-up
            times = []
            for _ in range(args.repeats):
                r = torchpt.render(scene, spp=args.spp, settings=settings)
                times.append(r.time_seconds)
            t = sorted(times)[len(times) // 2]
            prof = torchpt.render(scene, spp=args.spp, settings=settings, profile_stages=True)
            samples = args.spp * args.resolution**2
            rows.append({"scene": Path(scene_name).stem, "variant": variant, "seconds": t,
                         "samples_per_s": samples / t,
                         "stage_seconds": {k: prof.stage_seconds.get(k, 0.0) for k in STAGES}})
            s = rows[-1]
            stages = " ".join(f"{k}={s['stage_seconds'][k] * 1e3:8.1f}" for k in STAGES)
            print(f"{s['scene']:16s} {variant:17s} {t:8.3f}s {s['samples_per_s'] / 1e6:8.3f} Msamples/s  [ms] {stages}",
                  flush=True)
    meta = {"date": datetime.date.today().isoformat(), "device": str(dev),
            "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or platform.machine(),
            "torch": torch.__version__, "threads": torch.get_num_threads(), "resolution": args.resolution,
            "spp": args.spp, "depth": args.depth, "integrator": args.integrator, "compile": args.compile,
            "command": " ".join(sys.argv)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "bench_render.json", json.dumps({"meta": meta, "rows": rows}, indent=2))
    print("\n| scene | variant | s | Msamples/s | " + " | ".join(f"{k} ms" for k in STAGES) + " |")
    print("|---|---|---|---|" + "---|" * len(STAGES))
    for s in rows:
        print(f"| {s['scene']} | {s['variant']} | {s['seconds']:.3f} | {s['samples_per_s'] / 1e6:.3f} | "
              + " | ".join(f"{s['stage_seconds'][k] * 1e3:.1f}" for k in STAGES) + " |")
    print(f"\nwrote {out / 'bench_render.json'}  ({meta['device_name']}, {meta['date']})")


if __name__ == "__main__":
    main()
