#!/usr/bin/env python
"""Launch shapes of the Triton BVH kernels on the rays of one real batch (CUDA).

    python scripts/bench_triton_launch.py --scene cornell --paths 4194304

Traces one NEE batch, keeping each bounce's closest-hit rays and shadow rays, then
times, per (rays per program, warps): the closest-hit query, the any-hit query, and the
fused shadow kernel (any hit of triangles and spheres plus the atomic adds), summed over
the bounces, with the unfused shadow route (any-hit, sphere test, ``index_add``) as the
same-run baseline. Prints a table and writes ``<out>/triton_launch.json``.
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
from torchpt.geometry import bvh_triton  # noqa: E402
from torchpt.geometry.intersect import add_unoccluded_by_mask  # noqa: E402
from torchpt.integrator import PathTracer  # noqa: E402
from torchpt.io.atomic import write_text_atomic  # noqa: E402

SHAPES = [(32, 1), (64, 1), (64, 2), (128, 2), (128, 4), (256, 4), (256, 8)]


def _time_ms(fn, reps: int) -> float:
    """Median device time of ``fn()`` over ``reps`` runs after one warm-up (ms); on a CPU
    (a check of this script under TRITON_INTERPRET=1) the wall time."""
    fn()
    times = []
    for _ in range(reps):
        if not torch.cuda.is_available():
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
            continue
        a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        a.record()
        fn()
        b.record()
        b.synchronize()
        times.append(a.elapsed_time(b))
    return sorted(times)[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="cornell")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--paths", type=int, default=1 << 22)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--shapes", default=",".join(f"{b}x{w}" for b, w in SHAPES),
                    help="launch shapes to time, as BLOCKxWARPS,...")
    ap.add_argument("--out", default="bench_out")
    args = ap.parse_args()

    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    scene = torchpt.load_scene(args.scene)
    scene.camera.width = scene.camera.height = args.resolution
    scene = scene.to(dev)
    tracer = PathTracer(scene, RenderSettings(max_depth=args.depth, integrator="nee", accel="triton"))
    acc = tracer.accel
    closest, shadows = [], []
    real_closest, real_shadow = acc.closest_hit, acc.add_unoccluded

    def keep_closest(o, d):
        closest.append((o.clone(), d.clone()))
        return real_closest(o, d)

    def keep_shadow(o, d, t_max, path, contrib, radiance):
        shadows.append((o.clone(), d.clone(), t_max.clone(), path.clone(), contrib.clone(), radiance.clone()))
        return real_shadow(o, d, t_max, path, contrib, radiance)

    acc.closest_hit, acc.add_unoccluded = keep_closest, keep_shadow
    hw = args.resolution ** 2
    idx = torch.arange(args.paths, device=dev)
    tracer.trace(idx % hw, idx // hw)
    acc.closest_hit, acc.add_unoccluded = real_closest, real_shadow
    if dev.type == "cuda":
        torch.cuda.synchronize()
    kern = acc.kernel
    rows = []
    default = dict(bvh_triton.LAUNCH)
    base = sum(_time_ms(lambda s=s: add_unoccluded_by_mask(acc, *s[:5], s[5]), args.reps) for s in shadows)
    for shape in [tuple(int(x) for x in sh.split("x")) for sh in args.shapes.split(",")]:
        bvh_triton.LAUNCH["query"] = bvh_triton.LAUNCH["shadow"] = shape
        row = {"block": shape[0], "warps": shape[1],
               "closest_ms": sum(_time_ms(lambda c=c: kern._launch(c[0], c[1], None, False), args.reps)
                                 for c in closest),
               "any_hit_ms": sum(_time_ms(lambda s=s: kern._launch(s[0], s[1], s[2], True), args.reps)
                                 for s in shadows),
               "shadow_fused_ms": sum(_time_ms(lambda s=s: acc.add_unoccluded(*s[:5], s[5]), args.reps)
                                      for s in shadows)}
        rows.append(row)
    print(f"{args.scene}, {args.paths} paths, depth {args.depth}, {(torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'cpu')}: "
          f"{len(closest)} closest-hit batches, {len(shadows)} shadow batches "
          f"({sum(s[0].shape[0] for s in shadows)} shadow rays)")
    print(f"unfused shadow route (any-hit kernel at {default['query']}, sphere test, "
          f"index_add): {base:.2f} ms")
    print(f"{'block':>6} {'warps':>5} {'closest ms':>11} {'any-hit ms':>11} {'fused shadow ms':>16}")
    for r in rows:
        print(f"{r['block']:6d} {r['warps']:5d} {r['closest_ms']:11.2f} {r['any_hit_ms']:11.2f} "
              f"{r['shadow_fused_ms']:16.2f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "triton_launch.json", json.dumps({
        "scene": args.scene, "paths": args.paths, "depth": args.depth, "device": (torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'cpu'),
        "default_launch": default, "unfused_shadow_ms": base, "shapes": rows}, indent=2))


if __name__ == "__main__":
    main()
