#!/usr/bin/env python
"""Time torchpt.denoise.atrous_graph against the plain fused call (same run, same inputs).

    python scripts/time_atrous_graph.py --size 1080x1920 --levels 5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_denoise import random_gbuffer, timeit  # noqa: E402

from torchpt.denoise import atrous, atrous_graph  # noqa: E402
from torchpt.denoise import triton_atrous as T  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", default="1080x1920")
    p.add_argument("--levels", type=int, default=5)
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    dev = torch.device("cuda")
    c, n, x = random_gbuffer(h, w, dev)
    with torch.no_grad():
        call = lambda: atrous(c, n, x, levels=args.levels)  # noqa: E731
        quiet = lambda: atrous(c, n, x, levels=args.levels, warn_nonfinite=False)  # noqa: E731
        g = atrous_graph(c, n, x, levels=args.levels)
        ref = call()
        err = float(((g() - ref).abs() / ref.abs().clamp_min(1e-6)).max())
        res = {"gpu": torch.cuda.get_device_name(), "size": args.size, "levels": args.levels,
               "variant": T.DEFAULT_VARIANT.name, "torch": torch.__version__, "max_rel_err_vs_call": err}
        for name, fn in (("call_ms", call), ("call_no_count_ms", quiet), ("graph_ms", g), ("call_ms_again", call)):
            res[name] = timeit(fn, dev, warmup=5, repeats=args.repeats)
    print(json.dumps(res, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
