#!/usr/bin/env python
"""Driver for reading the fused denoiser's hardware counters with Nsight Compute.

    ncu --clock-control none -k regex:_level --launch-skip 10 --launch-count 5 \\
        --section SpeedOfLight --section MemoryWorkloadAnalysis --section WarpStateStats \\
        python scripts/ncu_denoise.py --variant il-8x32w4-dyn

Each variant named runs ``atrous()`` three times at 1920×1080, L = 5, on the fused path:
two calls compile and warm up (10 level launches), the third is the one to profile (its
5 level kernels are levels 0–4). With several variants, skip 15 per variant before it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_denoise import random_gbuffer  # noqa: E402

from torchpt.denoise import atrous  # noqa: E402
from torchpt.denoise import triton_atrous as T  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", action="append", required=True, help="Variant name; may repeat")
    ap.add_argument("--size", default="1080x1920", help="HxW")
    ap.add_argument("--levels", type=int, default=5)
    args = ap.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    c, n, x = random_gbuffer(h, w, torch.device("cuda"))
    for name in args.variant:
        with T.use_variant(name):
            for _ in range(3):
                atrous(c, n, x, levels=args.levels, phi_color=0.5, phi_normal=0.1, phi_position=0.5, backend="triton")
        torch.cuda.synchronize()
        print(f"ran {name}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
