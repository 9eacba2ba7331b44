#!/usr/bin/env python
"""On CUDA: Triton traversal == torch BVH traversals == brute force, for real meshes.

For the bunny and dragon_48k, with random (incoherent) rays and camera rays: the GPU
build passes ``check_invariants``; closest hits agree (identical hit masks, t to 1e-5
relative, triangle ids equal except exact ties; Triton vs torch: at most 2 rays per
100k may differ, from FMA rounding at shared edges);
any-hit agrees; ``make_intersector(scene, 'auto')`` picks Triton. Every torch traversal
(``--variants``, default: wavefront and sweep at widths 4 and 8, masked, and sweep at
width 8 with ``compile: true``'s fused tests, ``sweep:8:compile``) is checked
against brute force (closest and any-hit, on a subsample) and against the device's
default traversal (all rays), and timed. Prints PASS/FAIL per check and exits non-zero
on any FAIL.

    python scripts/check_accel_cuda.py            # ~1 min on an H100, most of it Triton JIT + loading
"""

from __future__ import annotations

import copy
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from torchpt.geometry.accel_testing import camera_rays, compare_hits, load_mesh_scene, random_rays, scene_bounds  # noqa: E402
from torchpt.geometry.bvh import BVHIntersector, check_invariants  # noqa: E402
from torchpt.geometry.intersect import BruteForce, make_intersector  # noqa: E402

# Meshes: $TORCHPT_ASSETS, else ../shared/assets next to the checkout, else ./shared/assets.
ASSETS = Path(os.environ.get("TORCHPT_ASSETS") or next(
    (p for p in (ROOT.parent / "shared" / "assets", ROOT / "shared" / "assets") if p.is_dir()),
    ROOT.parent / "shared" / "assets"))
failures = []


def report(name, ok, detail=""):
    print(f"{'PASS' if ok else 'FAIL'}  {name}  {detail}", flush=True)
    if not ok:
        failures.append(name)


def main():
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda", help="cpu only to smoke-test this script (TRITON_INTERPRET=1)")
    ap.add_argument("--rays", type=int, default=1 << 18)
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--brute", type=int, default=16384, help="rays checked against brute force")
    ap.add_argument("--meshes", default="bunny.obj,dragon_48k.ply")
    ap.add_argument("--variants", default="wavefront:4,wavefront:8,sweep:4,sweep:8,masked,sweep:8:compile",
                    help="torch traversals to check, VARIANT[:WIDTH[:compile]] (see bvh.VARIANTS)")
    a = ap.parse_args()
    dev = torch.device(a.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        print("FAIL  CUDA is not available")
        return 1
    from torchpt.geometry import bvh_triton
    if not bvh_triton.available():
        print("FAIL  triton is not importable")
        return 1
    from torchpt.geometry.bvh_triton import TritonBVHIntersector
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    for mesh in a.meshes.split(","):
        path = ASSETS / mesh
        if not path.is_file():
            report(f"{mesh} present", False, str(path))
            continue
        sc = load_mesh_scene(path, device=dev)
        lo, hi = scene_bounds(sc)
        t0 = time.perf_counter()
        tor = BVHIntersector(sc)
        sync()
        build = time.perf_counter() - t0
        try:
            check_invariants(tor.bvh, sc.triangles.vertices)
            report(f"{mesh} build invariants", True, f"({build:.3f} s incl. first-call overhead, "
                   f"{tor.bvh.num_nodes} nodes, depth {tor.bvh.depth})")
        except AssertionError as e:
            report(f"{mesh} build invariants", False, str(e))
        tri = TritonBVHIntersector(sc)
        auto = make_intersector(sc, "auto")
        if dev.type == "cuda":
            report(f"{mesh} auto picks triton", isinstance(auto, TritonBVHIntersector), type(auto).__name__)
        brute = BruteForce(sc)
        for kind, (o, d) in {"random": random_rays(lo, hi, a.rays, seed=1),
                             "camera": camera_rays(lo, hi, a.res)}.items():
            h_tor = tor.closest_hit(o, d)
            h_tri = tri.closest_hit(o, d)
            r = compare_hits(h_tor, h_tri)
            # Triton contracts a*b+c into FMAs, torch does not: a ray grazing a shared edge may
            # land on the neighbour triangle (a tie) or, very rarely, slip through in one of
            # the two (Moller-Trumbore is not watertight). Allow 2 such rays per 100k.
            same = (h_tor.prim == h_tri.prim) & h_tor.hit
            ok = (r["mask_diff"] <= 2e-5 * r["n"] and r["t_rel"] <= 1e-5 and r["id_diff_not_tie"] <= 2e-5 * r["n"]
                  and r["finite"] and torch.allclose(h_tor.bary[same], h_tri.bary[same], atol=1e-5))
            report(f"{mesh} {kind} triton == torch (closest)", ok, str(r))
            sub = torch.linspace(0, o.shape[0] - 1, min(a.brute, o.shape[0]), device=dev).long().unique()
            h_bf = brute.closest_hit(o[sub], d[sub])
            r = compare_hits(h_bf, h_tor.select(sub))
            report(f"{mesh} {kind} torch == brute (closest, subsample)", r["ok"], str(r))
            r = compare_hits(h_bf, h_tri.select(sub))
            report(f"{mesh} {kind} triton == brute (closest, subsample)",
                   r["mask_diff"] <= 1 and r["t_rel"] <= 1e-5 and r["id_diff_not_tie"] <= 1, str(r))
            tm = torch.rand(o.shape[0], device=dev, generator=torch.Generator(device=dev).manual_seed(3)) * float((hi - lo).norm())
            a_tor, a_tri = tor.any_hit(o, d, tm), tri.any_hit(o, d, tm)
            a_bf = brute.any_hit(o[sub], d[sub], tm[sub])
            report(f"{mesh} {kind} any-hit triton == torch == brute", int((a_tor != a_tri).sum()) <= 2e-5 * o.shape[0]
                   and torch.equal(a_bf, a_tor[sub]), f"{int((a_tor != a_tri).sum())} / {int((a_bf != a_tor[sub]).sum())} differ")
            report(f"{mesh} {kind} any-hit(inf) == closest hit mask",
                   torch.equal(tri.any_hit(o, d, torch.full_like(tm, float("inf"))), h_tri.hit))
            n = o.shape[0]
            variants = []
            for v in a.variants.split(","):
                name, _, rest = v.partition(":")
                width, _, flag = rest.partition(":")
                acc = copy.copy(tor)  # same tree, same spheres; only the traversal differs
                acc.tris = copy.copy(tor.tris)
                acc.tris.variant, acc.tris.width = name, int(width) if width else None
                # ":compile": the slab and triangle tests through torch.compile (compile: true),
                # whose FMAs may move a grazing ray as Triton's do: the Triton tolerance.
                fused = flag == "compile"
                acc.tris.compile = fused
                variants.append((f"torch {v}", acc))
                h = acc.closest_hit(o, d)
                for ref_name, ref_h in (("torch default", h_tor), ("brute", h_bf)):
                    r = compare_hits(ref_h, h if ref_h is h_tor else h.select(sub))
                    m = r["n"]
                    ok = (r["mask_diff"] <= 2e-5 * m + (ref_h is h_bf) and r["t_rel"] <= 1e-5
                          and r["id_diff_not_tie"] <= 2e-5 * m + (ref_h is h_bf)) if fused else r["ok"]
                    report(f"{mesh} {kind} torch {v} == {ref_name} (closest{'' if ref_h is h_tor else ', subsample'})",
                           ok, str(r))
                a_v = acc.any_hit(o, d, tm)
                n_diff = int((a_bf != a_v[sub]).sum())
                report(f"{mesh} {kind} torch {v} any-hit == brute", n_diff <= (1 if fused else 0), f"{n_diff} differ")
            for name, q in [("torch", tor), ("triton", tri)] + variants:
                sync()
                t0 = time.perf_counter()
                q.closest_hit(o, d)
                sync()
                dt = time.perf_counter() - t0
                print(f"      {mesh} {kind} {name}: {n / dt / 1e6:.1f} Mrays/s ({n} rays)")
    print("PASS" if not failures else f"FAIL ({len(failures)} checks): {failures}")
    return 0 if not failures else 1


if __name__ == "__main__":
    sys.exit(main())
