#!/usr/bin/env python
"""Tensor operations one trace issues, by stage (a count, not a time).

    python scripts/count_ops.py --integrator nee [--compile]

On a GPU that is bound by issuing operations, a trace costs about its count of issued
operations, so the count is a device-free proxy for what changes do there. Traces one
warm batch (cornell, 64x64, one sample per pixel, depth 8) on the CPU under
``torch.profiler`` and counts the top-level aten operations other than views, grouped by
the stage they run in (compiled graphs count as one call each, plus their own leftovers).
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torchpt  # noqa: E402
from torchpt.config import RenderSettings  # noqa: E402
from torchpt.integrator import PathTracer  # noqa: E402

VIEWS = {"aten::view", "aten::slice", "aten::select", "aten::unsqueeze", "aten::squeeze", "aten::expand", "aten::t",
         "aten::transpose", "aten::permute", "aten::reshape", "aten::alias", "aten::as_strided", "aten::unbind",
         "aten::split", "aten::chunk", "aten::narrow", "aten::_unsafe_view", "aten::detach", "aten::lift_fresh"}


def count(scene_name: str, integrator: str, compile_: bool, resolution: int, depth: int,
          masked_shadows: bool | None = None, timed: int = 0) -> tuple[int, dict, list]:
    PathTracer.MASKED_SHADOWS = masked_shadows
    scene = torchpt.load_scene(scene_name)
    scene.camera.width = scene.camera.height = resolution
    tracer = PathTracer(scene, RenderSettings(max_depth=depth, integrator=integrator, compile=compile_))
    n = resolution * resolution
    pixel, sample = torch.arange(n), torch.zeros(n, dtype=torch.int64)
    for _ in range(2):  # warm-up (and compile)
        tracer.trace(pixel, sample, True)
    if timed:
        import time
        times = []
        for _ in range(timed):
            t0 = time.perf_counter()
            tracer.trace(pixel, sample, True)
            times.append(time.perf_counter() - t0)
        print(f"wall per batch: {1e3 * sorted(times)[len(times) // 2]:.1f} ms (median of {timed}, "
              f"{torch.get_num_threads()} thread(s))")
    with torch.profiler.profile() as prof:
        tracer.trace(pixel, sample, True)

    def stage(e):
        p = e.cpu_parent
        while p is not None and p.name.startswith(("aten::", "Torch")):
            p = p.cpu_parent
        name = p.name if p is not None else "-"
        return "compiled graphs" if name.startswith(("## Call CompiledFxGraph", "Pregraph")) else name

    by_stage, by_op = collections.Counter(), collections.Counter()
    for e in prof.events():
        top = e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")
        if e.name.startswith("aten::") and top and e.name not in VIEWS:
            by_stage[stage(e)] += 1
            by_op[e.name] += 1
    return sum(by_stage.values()), dict(by_stage), by_op.most_common(12)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="cornell")
    ap.add_argument("--integrator", default="nee")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--masked-shadows", type=int, choices=(0, 1), default=None,
                    help="1: shadow rays masked, as on GPUs; 0: compacted (the CPU default)")
    ap.add_argument("--time", type=int, default=0, metavar="N",
                    help="also print the median wall time of N warm batches (with --threads 1 the "
                         "work per op is negligible at the default size: host dispatch alone)")
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    masked = None if a.masked_shadows is None else bool(a.masked_shadows)
    total, stages, ops = count(a.scene, a.integrator, a.compile, a.resolution, a.depth, masked, a.time)
    print(f"{a.scene} {a.integrator}{' compile' if a.compile else ''}"
          f"{'' if masked is None else ' masked' if masked else ' compacted'}: {total} operations")
    for k, v in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"  {k:24s} {v:6d}")
    print("  most issued: " + ", ".join(f"{k[6:]} {v}" for k, v in ops))


if __name__ == "__main__":
    main()
