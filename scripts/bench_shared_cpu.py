"""A CPU render alone and beside one busy process, per OpenMP wait policy.

    python scripts/bench_shared_cpu.py --spp 16 --resolution 64 --repeats 2

Prints a markdown table and writes bench_out/shared_cpu/shared_cpu.json
(see torchpt/bench/shared_cpu.py).
"""

import argparse

from torchpt.bench.shared_cpu import markdown, run

p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("--spp", type=int, default=16)
p.add_argument("--resolution", type=int, default=64)
p.add_argument("--repeats", type=int, default=2)
p.add_argument("--out", default="bench_out/shared_cpu")
a = p.parse_args()
print(markdown(run(a.spp, a.resolution, a.repeats, out=a.out)), end="")
