#!/usr/bin/env python
"""Eager against compiled ray queries: the sphere test and the dense triangle test.

    python scripts/bench_ray_queries.py --device cpu --out bench_out/ray_queries.json

``compile: true`` compiles these queries only on devices where
``torchpt.compiling.compiles_ray_query`` says that pays. This benchmark is the evidence
for that choice. It times each query eager and through torch.compile (after a warm-up that
pays the compile) on uniformly random rays inside the scene's bounds; the dense test is
also compared with the per-object culled brute force that runs without compile. It prints
a table and writes JSON.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torchpt  # noqa: E402
from torchpt.compiling import compiled_or_eager  # noqa: E402
from torchpt.geometry.intersect import BruteForce, SphereSet, _dense_closest, _spheres_closest  # noqa: E402
from torchpt.io.atomic import write_text_atomic  # noqa: E402


def best_ms(fn, device, repeats: int) -> float:
    fn()
    fn()
    ts = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    return 1e3 * min(ts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--rays", type=int, default=147456, help="rays per query (default: one 384² frame)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None, help="JSON file to write")
    args = ap.parse_args()
    dev = torch.device(args.device)
    torch.manual_seed(0)

    rows = []
    for scene_name, query in (("cornell-spheres", "spheres"), ("cornell-spheres", "dense triangles")):
        scene = torchpt.load_scene(scene_name).to(dev, torch.float32)
        v = scene.triangles.vertices.reshape(-1, 3)
        lo, hi = v.min(0).values, v.max(0).values
        o = lo + (hi - lo) * torch.rand(args.rays, 3, device=dev)
        d = torch.nn.functional.normalize(torch.randn(args.rays, 3, device=dev), dim=1)
        if query == "spheres":
            sph = SphereSet.from_scene(scene)
            fn, inputs, size = _spheres_closest, (sph.A, sph.b, o, d), f"{sph.A.shape[0]} spheres"
        else:
            bf = BruteForce(scene)
            fn, size = _dense_closest, f"{bf.num_triangles} triangles"
            inputs = (o, d, bf.v0, bf.e1, bf.e2, bf.degenerate, False)
        compiled = compiled_or_eager(fn, query)
        eager_ms = best_ms(lambda: fn(*inputs), dev, args.repeats)
        compiled_ms = best_ms(lambda: compiled(*inputs), dev, args.repeats)
        row = {"scene": scene_name, "query": query, "size": size, "rays": args.rays,
               "eager_ms": eager_ms, "compiled_ms": compiled_ms, "compiled_over_eager": compiled_ms / eager_ms}
        if query != "spheres":  # what runs without compile: the per-object culled brute force
            row["culled_eager_ms"] = best_ms(lambda: bf._triangles_closest(o, d), dev, args.repeats)
        rows.append(row)

    print("| query | scene | size | rays | eager ms | compiled ms | compiled / eager | culled brute force, eager ms |")
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        culled = f"{r['culled_eager_ms']:.1f}" if "culled_eager_ms" in r else "–"
        print(f"| {r['query']} | {r['scene']} | {r['size']} | {r['rays']} | {r['eager_ms']:.1f} | "
              f"{r['compiled_ms']:.1f} | {r['compiled_over_eager']:.2f} | {culled} |")
    if args.out:
        meta = {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "device": str(dev),
                "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else platform.processor() or "cpu",
                "torch": torch.__version__, "threads": torch.get_num_threads()}
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out, json.dumps({"meta": meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
