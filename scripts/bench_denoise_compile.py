#!/usr/bin/env python
"""How ``atrous(backend='compile')`` should build a level: four ways, timed side by side.

The torch path's target is ≤ 5 ms for 5 levels at 1920×1080 (fp32, no grad). A level
can be traced as one reduction over a 5×5 tap grid ("tap-grid") or as the eager per-tap
loop ("per-tap", a chain of pointwise ops); and compiled with dynamic=True (one graph
for every step and size) or dynamic=None (sizes specialised, the step dynamic once it
changes). Each form first compiles in its own process, all at once, to fill inductor's
and triton's on-disk caches; then each is timed alone, one after the other (cache hits),
so no timing overlaps another process's GPU work. Prints a table, writes JSON.

    python scripts/bench_denoise_compile.py --out bench_out/denoise_compile.json
    python scripts/bench_denoise_compile.py --device cpu --size 64x96 --repeats 2 --out /tmp/c.json  # smoke
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORMS = ["tap-grid:dyn", "tap-grid:auto", "per-tap:dyn", "per-tap:auto"]


def one(form: str, size: str, levels: int, repeats: int, device: str, warm: bool) -> dict:
    """Compile (and unless ``warm``, time) one form in this process."""
    import torch

    sys.path.insert(0, str(ROOT / "scripts"))
    sys.path.insert(0, str(ROOT))
    from bench_denoise import random_gbuffer, timeit

    from torchpt.denoise import atrous
    from torchpt.denoise import functional as Fn

    shape, dyn = form.split(":")
    Fn.COMPILE_OPTIONS.update(form=shape, dynamic=True if dyn == "dyn" else None)
    h, w = (int(v) for v in size.split("x"))
    dev = torch.device(device)
    c, n, x = random_gbuffer(h, w, dev)
    with torch.no_grad():
        ref = atrous(c, n, x, levels=levels, backend="torch")
        t0 = time.perf_counter()
        out = atrous(c, n, x, levels=levels, backend="compile")
        if dev.type == "cuda":
            torch.cuda.synchronize()
        first_s = time.perf_counter() - t0
        res = {"form": form, "first_call_s": first_s, "fell_back": bool(Fn._COMPILED.get("failed")),
               "max_rel_err": float(((out - ref).abs() / ref.abs().clamp_min(1e-3)).max())}
        if not warm:
            res["ms"] = timeit(lambda: atrous(c, n, x, levels=levels, backend="compile"), dev, warmup=3, repeats=repeats)
            res["eager_ms"] = timeit(lambda: atrous(c, n, x, levels=levels, backend="torch"), dev, warmup=2, repeats=repeats)
    return res


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--device", default="cuda")
    p.add_argument("--size", default="1080x1920", help="HxW")
    p.add_argument("--levels", type=int, default=5)
    p.add_argument("--repeats", type=int, default=25)
    p.add_argument("--forms", default=",".join(FORMS), help=f"comma-separated, of {FORMS}")
    p.add_argument("--timeout-s", type=float, default=240.0, help="per process")
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)  # a worker: this form only
    p.add_argument("--warm", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.size, args.levels, args.repeats, args.device, args.warm)), flush=True)
        return 0

    forms = [f for f in args.forms.split(",") if f]
    for f in forms:
        if f not in FORMS:
            p.error(f"unknown form {f!r}; one of {FORMS}")
    base = [sys.executable, __file__, "--size", args.size, "--levels", str(args.levels), "--repeats",
            str(args.repeats), "--device", args.device, "--out", args.out]

    def start(form: str, warm: bool) -> subprocess.Popen:
        return subprocess.Popen(base + ["--one", form] + (["--warm"] if warm else []), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def finish(proc: subprocess.Popen, form: str) -> dict:
        try:
            out, err = proc.communicate(timeout=args.timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            return {"form": form, "error": f"timed out after {args.timeout_s:.0f} s"}
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        if proc.returncode != 0 or not lines:
            return {"form": form, "error": (err or out).strip().splitlines()[-1:] or ["no output"]}
        return json.loads(lines[-1])

    t0 = time.perf_counter()
    procs = {f: start(f, warm=True) for f in forms}  # compile all at once (CPU-bound)
    warm = {f: finish(pr, f) for f, pr in procs.items()}
    print(f"# compiled {len(forms)} forms in parallel in {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    for f in forms:  # timed one at a time
        r = finish(start(f, warm=False), f)
        r["cold_first_call_s"] = warm[f].get("first_call_s")
        rows.append(r)
        print(f"  {f:14} " + (f"{r['ms']:8.3f} ms  eager {r['eager_ms']:8.3f} ms  err {r['max_rel_err']:.1e}  "
                               f"first call {r['cold_first_call_s']:.1f} s cold, {r['first_call_s']:.1f} s cached"
                               f"{'  FELL BACK' if r['fell_back'] else ''}" if "ms" in r else f"error: {r.get('error')}"),
              flush=True)
    import torch

    meta = {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "size": args.size,
            "levels": args.levels, "repeats": args.repeats, "torch": torch.__version__,
            "device": torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"}
    ok = [r for r in rows if "ms" in r and not r["fell_back"]]
    if ok:
        best = min(ok, key=lambda r: r["ms"])
        meta["best"] = best["form"]
        print(f"best: {best['form']} {best['ms']:.3f} ms")
    sys.path.insert(0, str(ROOT))
    from torchpt.io.atomic import write_text_atomic

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(Path(args.out), json.dumps({"meta": meta, "rows": rows}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
