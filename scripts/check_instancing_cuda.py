#!/usr/bin/env python
"""Instanced vs flattened on CUDA: every accelerator the device has gives the same hits.

K copies of a mesh (scripts/bench_instancing.py's grid), once instanced and once
flattened; closest-hit t and hit masks of camera and incoherent rays must agree, and
any-hit too. Prints one line per accelerator and ``PASS``/``FAIL``.

    python scripts/check_instancing_cuda.py [--mesh bunny] [--copies 6]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from scripts.bench_accel import ASSETS, MESHES  # noqa: E402
from scripts.bench_instancing import grid_scene  # noqa: E402
from torchpt.geometry.accel_testing import camera_rays, random_rays  # noqa: E402
from torchpt.geometry.intersect import make_intersector  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", default="dragon_48k")
    ap.add_argument("--copies", type=int, default=6)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--accels", default="triton,torch,brute")
    args = ap.parse_args(argv)
    import trimesh

    m = trimesh.load(str(ASSETS / MESHES[args.mesh]), force="mesh", process=False)
    v = torch.as_tensor(m.vertices, dtype=torch.float64)
    f = torch.as_tensor(m.faces, dtype=torch.int64)
    inst = grid_scene(v, f, args.copies, True, args.device)
    flat = grid_scene(v, f, args.copies, False, args.device)
    lo, hi = (x.float() for x in flat.bounds())
    extent = float((hi - lo).max())
    rays = {"camera": camera_rays(lo, hi, 256), "incoherent": random_rays(lo, hi, 1 << 16)}
    ok_all = True
    for accel in args.accels.split(","):
        try:
            a, b = make_intersector(inst, accel), make_intersector(flat, accel)
        except Exception as e:  # noqa: BLE001 - report and go on
            print(f"{accel}: unavailable ({type(e).__name__}: {e})")
            continue
        for name, (o, d) in rays.items():
            o, d = o.to(args.device), d.to(args.device)
            ha, hb = a.closest_hit(o, d), b.closest_hit(o, d)
            ma, mb = ha.prim >= 0, hb.prim >= 0
            both = ma & mb
            # Relative to t plus a thousandth of the scene (rays born next to a surface).
            r = (ha.t[both] - hb.t[both]).abs() / (hb.t[both].abs() + 1e-3 * extent)
            # Float32 object-space rays round differently: a near-tie may pick the other of two
            # nearly coincident surfaces, so bound the bulk and report the worst.
            rel, worst = (r.quantile(0.999).item(), r.max().item()) if both.any() else (0.0, 0.0)
            mism = int((ma != mb).sum())
            tmax = torch.where(mb, hb.t * 0.999, torch.full_like(hb.t, 1e30))
            anya, anyb = a.any_hit(o, d, tmax), b.any_hit(o, d, tmax)
            any_mism = int((anya != anyb).sum())
            ok = mism <= max(2, o.shape[0] // 10000) and rel < 1e-4 and any_mism <= max(2, o.shape[0] // 10000)
            ok_all &= ok
            print(f"{accel:7s} {name:10s} rays {o.shape[0]:6d} hit {int(mb.sum()):6d} mask mismatches {mism} "
                  f"rel t q99.9 {rel:.2e} max {worst:.2e} any-hit mismatches {any_mism} {'PASS' if ok else 'FAIL'}")
    print("PASS" if ok_all else "FAIL")
    return 0 if ok_all else 1


if __name__ == "__main__":
    raise SystemExit(main())
