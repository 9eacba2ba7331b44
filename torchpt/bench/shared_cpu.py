"""A CPU render alone and beside busy processes: does it degrade in proportion?

Each run is a fresh ``python -m torchpt render`` process (so OpenMP starts with the
wait policy under test) of the built-in cornell box on the CPU; its render seconds
come from the command's own report. A "busy" neighbour is a Python process spinning
on one core. Fair on C cores beside B busy processes is C / (C - B) ... C / max(C - B, 1)
times the idle time with a fair scheduler: 2x on 2 cores beside one.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from torchpt.io.atomic import write_text_atomic

BUSY = "while True: pass"
_SECONDS = re.compile(r"spp in ([0-9.]+) s render")


def render_seconds(spp: int = 16, resolution: int = 64, policy: str | None = None, threads: int | None = None,
                   out: str | Path = "bench_out/shared_cpu") -> float:
    """Render seconds of one ``torchpt render`` process; ``policy`` sets OMP_WAIT_POLICY
    (None: the command's default), ``threads`` OMP_NUM_THREADS."""
    env = dict(os.environ)
    env.pop("OMP_WAIT_POLICY", None)
    if policy:
        env["OMP_WAIT_POLICY"] = policy
    env.pop("OMP_NUM_THREADS", None)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    cmd = [sys.executable, "-m", "torchpt", "render", "cornell", "--spp", str(spp), "--resolution",
           f"{resolution}x{resolution}", "--device", "cpu", "--no-aovs", "--no-progress", "--out", str(out)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
    m = _SECONDS.search(r.stdout)
    if r.returncode != 0 or m is None:
        raise RuntimeError(f"render failed ({r.returncode}): {r.stdout[-500:]} {r.stderr[-1500:]}")
    return float(m.group(1))


def beside_busy(busy: int, fn, *args, **kw):
    """``fn(*args, **kw)`` while ``busy`` processes spin, one core each."""
    procs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(busy)]
    try:
        time.sleep(0.5 if busy else 0.0)  # let them get scheduled
        return fn(*args, **kw)
    finally:
        for p in procs:
            p.kill()
            p.wait()


def run(spp: int = 16, resolution: int = 64, repeats: int = 2, policies=(None, "ACTIVE"),
        out: str | Path = "bench_out/shared_cpu") -> dict[str, Any]:
    """Median render seconds alone and beside one busy process, per wait policy, with
    the load average before each; returns the rows and writes ``out/shared_cpu.json``."""
    rows = []
    for policy in policies:
        for busy in (0, 1):
            times, loads = [], []
            for _ in range(repeats):
                loads.append(os.getloadavg()[0])
                times.append(beside_busy(busy, render_seconds, spp, resolution, policy, out=out))
            rows.append({"policy": policy or "torchpt default (PASSIVE)", "busy": busy,
                         "seconds": sorted(times)[(len(times) - 1) // 2], "all_seconds": times, "load1_before": loads})
    for r in rows:
        idle = next(x for x in rows if x["policy"] == r["policy"] and x["busy"] == 0)["seconds"]
        r["ratio_to_idle"] = r["seconds"] / idle
    from torchpt.cpu_threads import available_cores

    result = {"cores": available_cores(), "spp": spp, "resolution": resolution, "rows": rows,
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    Path(out).mkdir(parents=True, exist_ok=True)
    write_text_atomic(Path(out) / "shared_cpu.json", json.dumps(result, indent=2))
    return result


def markdown(result: dict[str, Any]) -> str:
    lines = [f"{result['cores']} cores, cornell {result['resolution']}² {result['spp']} spp, {result['date']}", "",
             "| OMP_WAIT_POLICY | busy neighbours | render s (lower median) | × alone | load (1 min) before |",
             "|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['policy']} | {r['busy']} | {r['seconds']:.2f} | {r['ratio_to_idle']:.2f} | "
                     f"{', '.join(f'{x:.1f}' for x in r['load1_before'])} |")
    return "\n".join(lines) + "\n"
