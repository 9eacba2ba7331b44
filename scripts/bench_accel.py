#!/usr/bin/env python
"""Ray-query throughput (Mrays/s) and build time per accelerator and mesh size.

Backends: brute (small meshes only, on a ray subsample), the torch BVH (``torch``;
``torch_compile`` with the traversal's slab and triangle tests compiled, as
``compile: true`` does; ``--width`` sets the wide tree's width), embree (CPU, torchpt's
own Embree queries through the intersector) and embreex (the same Embree library through
the embreex package's robust scene, called on numpy arrays: another binding to compare with), triton (CUDA; ``--launch BLOCKxWARPS`` sets
the kernel's launch shape). Ray sets: primary rays (a pinhole camera framing the mesh,
RES x RES) and incoherent rays (origins uniform in the mesh's box, uniform directions).
Closest hit throughout. Every option is a ``TracerOptions`` field, passed as a render
would pass it.

    python scripts/bench_accel.py --device cpu --quick --out bench_accel_cpu.json
    python scripts/bench_accel.py --device cuda --quick --out bench_accel_cuda.json
    python scripts/bench_accel.py --device cuda --meshes dragon_871k --backends torch,torch_compile,triton --width 8

Prints a table; writes JSON with --out and a log-log plot (time per ray vs triangle
count) with --plot when matplotlib imports.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from torchpt.geometry.accel_testing import camera_rays, load_mesh_scene, random_rays, scene_bounds  # noqa: E402
from torchpt.io.atomic import atomic_path, write_text_atomic  # noqa: E402

# Meshes: $TORCHPT_ASSETS, else ../shared/assets next to the checkout, else ./shared/assets.
ASSETS = Path(os.environ.get("TORCHPT_ASSETS") or next(
    (p for p in (ROOT.parent / "shared" / "assets", ROOT / "shared" / "assets") if p.is_dir()),
    ROOT.parent / "shared" / "assets"))
MESHES = {"bunny": "bunny.obj", "dragon_11k": "dragon_11k.ply", "dragon_48k": "dragon_48k.ply",
          "dragon_202k": "dragon_202k.ply", "dragon_871k": "dragon_871k.ply"}


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, dev, reps):
    """Best wall time and best process CPU time of ``reps`` calls after one warm-up call.

    On a shared CPU the wall time includes the time other jobs held the cores; the CPU
    time (one torch thread) does not, so it is the steadier number there.
    """
    fn()
    sync(dev)
    best, best_cpu = float("inf"), float("inf")
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        fn()
        sync(dev)
        best, best_cpu = min(best, time.perf_counter() - t), min(best_cpu, time.process_time() - c)
    return best, best_cpu


def plot(rows, path, title):
    """Log-log plot of ns per ray against triangle count, a line per backend and ray set."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception:
        print("matplotlib is not importable: no plot")
        return
    fig, ax = plt.subplots(figsize=(7, 5))
    for b in sorted({r["backend"] for r in rows}):
        for k, ls in (("primary", "-"), ("incoherent", "--")):
            pts = sorted((r["triangles"], r["ns_per_ray"]) for r in rows if r["backend"] == b and r["rays"] == k)
            if pts:
                ax.plot(*zip(*pts), ls, marker="o", label=f"{b} {k}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("triangles")
    ax.set_ylabel("ns per ray")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")
    print(f"wrote {path}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--quick", action="store_true", help="fewer rays / repetitions (CPU: smaller ray sets)")
    ap.add_argument("--meshes", default=",".join(MESHES), help="comma-separated subset of " + ",".join(MESHES))
    ap.add_argument("--backends", default="brute,torch,embree,embreex,triton")
    ap.add_argument("--res", type=int, default=None, help="primary rays RES x RES (default 1024; CPU quick 256)")
    ap.add_argument("--incoherent", type=int, default=None, help="incoherent ray count (default 2^20)")
    ap.add_argument("--reps", type=int, default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    ap.add_argument("--width", type=int, default=None,
                    help="wide-node width of the torch traversal (default: TracerOptions.bvh_width's)")
    ap.add_argument("--launch", default=None, metavar="BLOCKxWARPS",
                    help="rays per program and warps of the Triton kernel (default: TracerOptions')")
    ap.add_argument("--brute-pairs", type=float, default=None, help="max (ray, triangle) pairs for brute force")
    ap.add_argument("--out", default=None, help="JSON results")
    ap.add_argument("--plot", default=None, help="PNG: time per ray vs triangle count (needs matplotlib)")
    ap.add_argument("--replot", default=None, metavar="JSON",
                    help="only redraw --plot from the rows of an earlier --out file (e.g. runs merged by hand)")
    a = ap.parse_args(argv)
    if a.replot:
        data = json.loads(Path(a.replot).read_text())
        plot(data["rows"], a.plot or str(Path(a.replot).with_suffix(".png")), data["device"])
        return 0
    dev = torch.device(a.device)
    if a.threads:
        torch.set_num_threads(a.threads)
    cpu = dev.type == "cpu"
    res = a.res or (256 if cpu and a.quick else 1024)
    n_inc = a.incoherent or ((1 << 16) if cpu and a.quick else 1 << 20)
    reps = a.reps or (1 if a.quick else 3)
    brute_pairs = a.brute_pairs or (1e7 if cpu else (2e9 if a.quick else 2e10))
    backends = a.backends.split(",")
    if cpu:
        backends = [b for b in backends if b != "triton"]
    else:
        backends = [b for b in backends if b not in ("embree", "embreex")]
    if "triton" in backends:
        from torchpt.geometry import bvh_triton
        if not bvh_triton.available():
            backends.remove("triton")
    if "embree" in backends:
        from torchpt.geometry import embree
        if not embree.available():
            backends.remove("embree")
    if "embreex" in backends:
        import importlib.util
        if importlib.util.find_spec("embreex") is None:
            backends.remove("embreex")

    from torchpt.geometry.brute import BruteForce
    from torchpt.geometry.bvh import BVHIntersector, TriangleBVH
    from torchpt.geometry.bvh_build import build_bvh
    from torchpt.options import TracerOptions

    launch = dict(zip(("triton_block", "triton_warps"), map(int, a.launch.lower().split("x")))) if a.launch else {}
    options = TracerOptions(bvh_width=a.width, **launch)

    rows = []
    for name in a.meshes.split(","):
        path = ASSETS / MESHES[name]
        if not path.is_file():
            print(f"skip {name}: {path} not found")
            continue
        sc = load_mesh_scene(path, device=dev)
        T = len(sc.triangles)
        lo, hi = scene_bounds(sc)
        ray_sets = {"primary": camera_rays(lo, hi, res), "incoherent": random_rays(lo, hi, n_inc, seed=0)}
        for backend in backends:
            build_s = 0.0
            if backend == "brute":
                acc = BruteForce.from_scene(sc)
                query = acc.closest_hit
            elif backend in ("torch", "torch_compile", "triton"):
                sync(dev)
                t0 = time.perf_counter()
                bvh = build_bvh(sc.triangles.vertices)
                sync(dev)
                build_s = time.perf_counter() - t0
                extra = {"nodes": bvh.num_nodes, "depth": bvh.depth, "sah": round(bvh.sah_cost(), 2)}
                if backend == "triton":
                    from torchpt.geometry.bvh_triton import TritonBVHIntersector, TritonTriangles
                    kernel = TritonTriangles(sc.triangles.vertices, bvh, options.triton_block, options.triton_warps)
                    acc = TritonBVHIntersector(kernel, None)
                    extra["launch"] = f"{kernel.block}x{kernel.warps}"
                else:
                    tris = TriangleBVH(sc.triangles.vertices, bvh=bvh, options=options,
                                       compiled=backend == "torch_compile")
                    sync(dev)
                    t0 = time.perf_counter()
                    _ = tris.wide  # the wide collapse is part of the build
                    sync(dev)
                    build_s += time.perf_counter() - t0
                    acc = BVHIntersector(tris, None)
                    extra.update(width=tris.width, compile=tris.compiled)
                query = acc.closest_hit
            elif backend == "embree":
                from torchpt.geometry.embree import EmbreeIntersector
                t0 = time.perf_counter()
                acc = EmbreeIntersector.from_scene(sc)
                build_s = time.perf_counter() - t0
                query = acc.closest_hit
            elif backend == "embreex":
                import numpy as np
                from embreex import mesh_construction, rtcore_scene
                t0 = time.perf_counter()
                acc = rtcore_scene.EmbreeScene(robust=True)
                mesh_construction.TriangleMesh(acc, sc.triangles.vertices.float().numpy())
                acc.run(np.zeros((1, 3), np.float32), np.array([[0.0, 0.0, 1.0]], np.float32))  # commits
                build_s = time.perf_counter() - t0
                query = None
            for kind, (o, d) in ray_sets.items():
                n = o.shape[0]
                if backend == "brute":
                    n = min(n, int(brute_pairs // T))
                    if n < 256:
                        continue
                    idx = torch.linspace(0, o.shape[0] - 1, n, device=dev).long()  # spread over the image
                    o, d = o[idx], d[idx]
                if backend == "embreex":
                    on = np.ascontiguousarray(o.cpu().numpy(), dtype=np.float32)
                    dn = np.ascontiguousarray(d.cpu().numpy(), dtype=np.float32)
                    secs, cpu_s = timed(lambda: acc.run(on, dn, output=1), dev, reps)
                else:
                    secs, cpu_s = timed(lambda: query(o, d), dev, reps)
                row = {"mesh": name, "triangles": T, "backend": backend, "rays": kind, "n_rays": n,
                       "build_s": round(build_s, 4), "seconds": secs, "mrays_s": n / secs / 1e6,
                       "ns_per_ray": secs / n * 1e9}
                if cpu:
                    row.update(cpu_seconds=cpu_s, mrays_s_cpu=n / cpu_s / 1e6)
                if backend in ("torch", "torch_compile", "triton"):
                    row.update(extra)
                rows.append(row)
                print(f"{name:12s} {T:8d} {backend:15s} {kind:10s} {n:8d} rays  build {build_s:7.3f} s  "
                      f"{row['mrays_s']:9.3f} Mrays/s" + (f" ({row['mrays_s_cpu']:.3f} by CPU time)" if cpu else ""),
                      flush=True)
            del acc
        del sc
        if dev.type == "cuda":
            torch.cuda.empty_cache()

    # -- table ------------------------------------------------------------------------------
    devname = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads)"
    print(f"\ndevice: {devname}; torch {torch.__version__}")
    print("| mesh | triangles | backend | rays | n rays | build s | Mrays/s | ns/ray |" + (" Mrays/s by CPU time |" if cpu else ""))
    print("|---|---:|---|---|---:|---:|---:|---:|" + ("---:|" if cpu else ""))
    for r in rows:
        print(f"| {r['mesh']} | {r['triangles']} | {r['backend']} | {r['rays']} | {r['n_rays']} | "
              f"{r['build_s']:.3f} | {r['mrays_s']:.3f} | {r['ns_per_ray']:.0f} |"
              + (f" {r['mrays_s_cpu']:.3f} |" if cpu else ""))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(a.out, json.dumps({"device": devname, "torch": torch.__version__, "argv": sys.argv[1:],
                                             "rows": rows}, indent=1))
        print(f"wrote {a.out}")
    if a.plot:
        plot(rows, a.plot, devname)
    return 0


if __name__ == "__main__":
    sys.exit(main())
