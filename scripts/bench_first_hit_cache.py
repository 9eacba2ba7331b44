"""First-hit caching: render time with and without it, pixel-centre pinhole renders.

    python scripts/bench_first_hit_cache.py --scene cornell --resolution 128 --spp 16 --repeats 3

The two settings take turns at every repeat; prints the median seconds of each and the
intersect and route stage times of one profiled render each.
"""

import argparse
import os
import time

from torchpt.cpu_threads import prefer_passive_waiting

prefer_passive_waiting()  # before torch loads OpenMP (see torchpt/cpu_threads.py)

import torch  # noqa: E402

import torchpt  # noqa: E402
from torchpt.config import RenderSettings  # noqa: E402

p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("--scene", default="cornell")
p.add_argument("--resolution", type=int, default=128)
p.add_argument("--spp", type=int, default=16)
p.add_argument("--repeats", type=int, default=3)
p.add_argument("--device", default="cpu")
a = p.parse_args()
scene = torchpt.load_scene(a.scene)
scene.camera.width = scene.camera.height = a.resolution
times = {True: [], False: []}
cpu = {True: [], False: []}  # process CPU seconds: less swayed than wall time by a shared machine's load
stages = {}
load = os.getloadavg()[0]
for i in range(a.repeats + 1):
    for cache in (True, False):
        s = RenderSettings(antialias=False, first_hit_cache=cache)
        t0, c0 = time.perf_counter(), time.process_time()
        r = torchpt.render(scene, spp=a.spp, seed=i, device=a.device, settings=s, profile_stages=(i == 0))
        if i == 0:  # the profiled (synchronised) warm-up run
            stages[cache] = r.stage_seconds
        else:
            times[cache].append(time.perf_counter() - t0)
            cpu[cache].append(time.process_time() - c0)
med = {k: sorted(v)[(len(v) - 1) // 2] for k, v in times.items()}  # the lower median
cmed = {k: sorted(v)[(len(v) - 1) // 2] for k, v in cpu.items()}
print(f"{a.scene} {a.resolution}² {a.spp} spp on {a.device} ({torch.get_num_threads()} threads), load "
      f"{load:.1f} -> {os.getloadavg()[0]:.1f}")
print("| first_hit_cache | wall s (lower median) | all wall s | CPU s (lower median) | all CPU s | intersect s "
      "| route s |\n|---|---|---|---|---|---|---|")
for k in (False, True):
    print(f"| {k} | {med[k]:.2f} | {', '.join(f'{x:.2f}' for x in times[k])} | {cmed[k]:.2f} | "
          f"{', '.join(f'{x:.2f}' for x in cpu[k])} | {stages[k].get('intersect', 0):.2f} | "
          f"{stages[k].get('route', 0):.2f} |")
print(f"speed-up: wall {med[False] / med[True]:.2f}x, CPU {cmed[False] / cmed[True]:.2f}x")
