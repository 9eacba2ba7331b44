#!/usr/bin/env bash
# compile: true against eager on one GPU, naive and nee, cornell 256², 64 spp (about
# 2 minutes on a fresh machine: the warm-up renders pay the compiles). Everything is
# packed into $OUT/results.tar.gz after every step.
source scripts/gpu_lib.sh
pack_results
for run in nee:eager nee:compile naive:compile naive:eager; do
  integ=${run%%:*}; mode=${run##*:}
  {
    flag=""; [ $mode = compile ] && flag="--compile"
    step "$integ-$mode" 90 python scripts/bench_render.py --device cuda --resolution 256 --spp 64 --scenes cornell \
      --variants sort+compact --integrator $integ --repeats 3 $flag --out "$OUT/$integ-$mode" > "$OUT/$integ-$mode.txt" 2>&1
    grep -E "^cornell" "$OUT/$integ-$mode.txt"; tail -2 "$OUT/$integ-$mode.txt" | grep -i "error\|warn" | head -2
    pack
  }
done
