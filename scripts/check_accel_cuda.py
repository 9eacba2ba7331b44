#!/usr/bin/env python
"""On CUDA: the Triton traversal, the torch BVH (eager and compiled) and brute force give
the same hits, up to float32 rounding, on real meshes and on instanced ones.

For the bunny and dragon_48k, with incoherent rays and camera rays:

- the GPU build passes ``check_invariants``; ``make_intersector(scene, 'auto')`` picks Triton;
- closest hits of Triton, of the torch BVH with ``compile: true``'s fused tests, and of
  brute force (on a subsample) against the eager torch BVH, each judged by
  ``accel_testing.compare_float32_hits``: every reported t within the float32 error
  bound of the Möller–Trumbore test (``accel_testing.float32_hit_bounds``: derived,
  not tuned), and a different triangle or a hit against a miss only at a measured tie
  or where the ray grazes an edge within that bound;
- any-hit answers likewise (``compare_float32_any_hits``), and any-hit with t_max = inf
  equals the closest hit's mask;
- instanced against flattened copies of dragon_11k through each accelerator.

Prints PASS/FAIL per check, the throughput of each backend, and exits non-zero on any
FAIL; a mesh missing from the assets folder is a SKIP line (a FAIL when none is there). ``--device cpu`` under ``TRITON_INTERPRET=1`` runs it on tiny sizes (a smoke test).

    python scripts/check_accel_cuda.py      # about a minute on an H100, most of it compiling
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from torchpt.geometry.accel_testing import (camera_rays, compare_float32_any_hits, compare_float32_hits,  # noqa: E402
                                            compare_hits, load_mesh_scene, mesh_grid_scene, random_rays, scene_bounds)
from torchpt.geometry.brute import BruteForce  # noqa: E402
from torchpt.geometry.bvh import BVHIntersector  # noqa: E402
from torchpt.geometry.bvh_build import check_invariants  # noqa: E402
from torchpt.geometry.intersect import make_intersector  # noqa: E402

# Meshes: $TORCHPT_ASSETS, else ../shared/assets next to the checkout, else ./shared/assets.
ASSETS = Path(os.environ.get("TORCHPT_ASSETS") or next(
    (p for p in (ROOT.parent / "shared" / "assets", ROOT / "shared" / "assets") if p.is_dir()),
    ROOT.parent / "shared" / "assets"))
failures: list[str] = []
timings: list[tuple[str, float]] = []


def report(name: str, ok: bool, detail: object = "") -> None:
    print(f"{'PASS' if ok else 'FAIL'}  {name}  {detail}", flush=True)
    if not ok:
        failures.append(name)


def timed(name: str, fn, n: int, sync) -> None:
    sync()
    t0 = time.perf_counter()
    fn()
    sync()
    timings.append((name, n / (time.perf_counter() - t0) / 1e6))


def check_mesh(path: Path, dev: torch.device, args, sync) -> None:
    from torchpt.geometry.bvh_triton import TritonBVHIntersector
    mesh = path.name
    sc = load_mesh_scene(path, device=dev)
    V = sc.triangles.vertices
    lo, hi = scene_bounds(sc)
    t0 = time.perf_counter()
    tor = BVHIntersector.from_scene(sc)
    sync()
    try:
        check_invariants(tor.bvh, V)
        report(f"{mesh} build invariants", True, f"({time.perf_counter() - t0:.3f} s with first-call overhead, "
               f"{tor.bvh.num_nodes} nodes, depth {tor.bvh.depth})")
    except AssertionError as e:
        report(f"{mesh} build invariants", False, str(e))
    tri = TritonBVHIntersector.from_scene(sc)
    # compile: true compiles the traversal's tests on GPUs only (compiles_ray_query); the
    # CPU smoke test checks the eager ones twice rather than wait for inductor.
    fused = BVHIntersector.from_scene(sc, compiled=dev.type != "cpu")
    if dev.type == "cuda":
        auto = make_intersector(sc, "auto")
        report(f"{mesh} auto picks triton", isinstance(auto, TritonBVHIntersector), type(auto).__name__)
    brute = BruteForce.from_scene(sc)
    for kind, (o, d) in {"random": random_rays(lo, hi, args.rays, seed=1),
                         "camera": camera_rays(lo, hi, args.res)}.items():
        n = o.shape[0]
        sub = torch.linspace(0, n - 1, min(args.brute, n), device=dev).long().unique()
        h = {"torch": tor.closest_hit(o, d), "triton": tri.closest_hit(o, d), "torch compiled": fused.closest_hit(o, d)}
        h_bf = brute.closest_hit(o[sub], d[sub])
        for name in ("triton", "torch compiled"):
            r = compare_float32_hits(h["torch"], h[name], o, d, V)
            report(f"{mesh} {kind} {name} == torch (closest)", r["ok"], r)
        for name in ("torch", "triton"):
            r = compare_float32_hits(h_bf, h[name].select(sub), o[sub], d[sub], V)
            report(f"{mesh} {kind} {name} == brute (closest, subsample)", r["ok"], r)
        t_max = torch.rand(n, device=dev, generator=torch.Generator(device=dev).manual_seed(3)) * float((hi - lo).norm())
        a = {"torch": tor.any_hit(o, d, t_max), "triton": tri.any_hit(o, d, t_max),
             "torch compiled": fused.any_hit(o, d, t_max)}
        for name in ("triton", "torch compiled"):
            r = compare_float32_any_hits(a["torch"], a[name], h["torch"], h[name], o, d, t_max, V)
            report(f"{mesh} {kind} {name} == torch (any hit)", r["ok"], r)
        r = compare_float32_any_hits(brute.any_hit(o[sub], d[sub], t_max[sub]), a["torch"][sub], h_bf,
                                     h["torch"].select(sub), o[sub], d[sub], t_max[sub], V)
        report(f"{mesh} {kind} torch == brute (any hit, subsample)", r["ok"], r)
        inf = torch.full_like(t_max, float("inf"))
        report(f"{mesh} {kind} triton any-hit(inf) == its closest-hit mask",
               torch.equal(tri.any_hit(o, d, inf), h["triton"].hit))
        for name, acc in (("torch", tor), ("triton", tri), ("torch compiled", fused)):
            timed(f"{mesh} {kind} {name}", lambda acc=acc: acc.closest_hit(o, d), n, sync)


def check_instancing(path: Path, dev: torch.device, args, sync) -> None:
    """Instanced and flattened copies of one mesh: the same hits through each accelerator,
    up to the rounding of rays mapped into object space (float32)."""
    import trimesh

    from torchpt import triton_warmup
    m = trimesh.load(str(path), force="mesh", process=False)
    inst = mesh_grid_scene(m.vertices, m.faces, args.copies, True, dev)
    flat = mesh_grid_scene(m.vertices, m.faces, args.copies, False, dev)
    lo, hi = (x.to(dev, torch.float32) for x in flat.bounds())
    extent = float((hi - lo).max())
    for accel in ("triton", "torch", "brute"):
        if accel == "triton" and dev.type != "cuda" and not triton_warmup.interpreted():
            continue
        a, b = make_intersector(inst, accel), make_intersector(flat, accel)
        for kind, (o, d) in {"camera": camera_rays(lo, hi, args.res // 2),
                             "random": random_rays(lo, hi, args.rays // 4, seed=5)}.items():
            ha, hb = a.closest_hit(o, d), b.closest_hit(o, d)
            r = compare_hits(hb, ha, rtol=1e-4)
            both = ha.hit & hb.hit
            # Mapped rays round differently from world ones: relative to t plus a thousandth
            # of the scene (rays born next to a surface), the bulk agrees to 1e-4.
            rel = (ha.t[both] - hb.t[both]).abs() / (hb.t[both].abs() + 1e-3 * extent)
            q = float(rel.quantile(0.999)) if bool(both.any()) else 0.0
            t_max = torch.where(hb.hit, hb.t * 0.999, torch.full_like(hb.t, 1e30))
            any_diff = int((a.any_hit(o, d, t_max) != b.any_hit(o, d, t_max)).sum())
            allowed = max(2, o.shape[0] // 10000)
            report(f"instanced {path.name} x{args.copies} {accel} {kind} == flattened",
                   r["mask_diff"] <= allowed and q < 1e-4 and any_diff <= allowed,
                   f"mask differ {r['mask_diff']}, rel t q99.9 {q:.2e}, any-hit differ {any_diff} (allowed {allowed})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda", help="cpu: a smoke test under TRITON_INTERPRET=1, with small sizes")
    ap.add_argument("--rays", type=int, default=None, help="incoherent rays per mesh (default 2^18; CPU 256)")
    ap.add_argument("--res", type=int, default=None, help="camera rays RES x RES (default 512; CPU 12)")
    ap.add_argument("--brute", type=int, default=16384, help="rays checked against brute force")
    ap.add_argument("--meshes", default="bunny.obj,dragon_48k.ply")
    ap.add_argument("--instanced", default="dragon_11k.ply", help="mesh of the instancing check ('' to skip)")
    ap.add_argument("--copies", type=int, default=6)
    args = ap.parse_args(argv)
    dev = torch.device(args.device)
    cpu = dev.type == "cpu"
    args.rays = args.rays or (256 if cpu else 1 << 18)
    args.res = args.res or (12 if cpu else 512)
    if dev.type == "cuda" and not torch.cuda.is_available():
        print("FAIL  CUDA is not available")
        return 1
    from torchpt import triton_warmup
    from torchpt.geometry import bvh_triton
    if not bvh_triton.available() or (cpu and not triton_warmup.interpreted()):
        print("FAIL  triton is not importable" if not bvh_triton.available() else
              "FAIL  --device cpu needs TRITON_INTERPRET=1")
        return 1
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    start = time.perf_counter()
    checked = 0
    for mesh in filter(None, args.meshes.split(",")):
        if not (ASSETS / mesh).is_file():
            print(f"SKIP  {mesh}: not found at {ASSETS / mesh} (TORCHPT_ASSETS=DIR points elsewhere)")
            continue
        check_mesh(ASSETS / mesh, dev, args, sync)
        checked += 1
    if args.instanced:
        path = ASSETS / args.instanced
        if path.is_file():
            check_instancing(path, dev, args, sync)
            checked += 1
        else:
            print(f"SKIP  instancing: {args.instanced} not found at {path}")
    if not checked:
        report("at least one mesh found to check", False, f"none of the meshes under {ASSETS}")
    print("\n| rays | Mrays/s |\n|---|---:|")
    for name, rate in timings:
        print(f"| {name} | {rate:.1f} |")
    device = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "CPU (Triton interpreter)"
    print(f"\n{device}, torch {torch.__version__}, {time.perf_counter() - start:.0f} s")
    print("PASS" if not failures else f"FAIL ({len(failures)} checks): {failures}")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
