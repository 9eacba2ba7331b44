#!/usr/bin/env bash
# One call (about 9 minutes on a fresh H100) for the three open GPU targets: the torch
# BVH with its slab test compiled (issue 4); NEE vs naive on cornell with and without
# `compile: true` (issue 6); the denoiser's check and timing table (issue 3); then `scripts/profile_trace.py` on one NEE batch, its shadow rays
# masked and compacted (host time, kernels, syncs). Packed into $OUT/results.tar.gz
# after every step.
source scripts/gpu_lib.sh
pack_results
step bench-accel-compile 60 python scripts/bench_accel.py --device cuda --quick --meshes dragon_871k \
  --backends torch_sweep,torch_sweep_compile --width 8 --out "$OUT/bench_accel_compile.json" > "$OUT/bench_accel_compile.txt" 2>&1
grep "^| dragon" "$OUT/bench_accel_compile.txt"
pack
step bench-nee-cornell 190 python -m torchpt bench --config configs/bench/gpu-nee.yaml --scenes cornell \
  --variants naive nee naive-compile nee-compile --out "$OUT/gpu-nee-cornell" --no-plots > "$OUT/bench_nee_cornell.txt" 2>&1
grep -v "spp " "$OUT/bench_nee_cornell.txt" | tail -9
pack
step check-denoise 150 python scripts/check_denoise_cuda.py > "$OUT/denoise_check.txt" 2>&1
tail -12 "$OUT/denoise_check.txt"
for run in nee:1 nee:0; do
  integ=${run%%:*}; m=${run##*:}; flag=""; [ -n "$m" ] && flag="--masked-shadows $m"
  step "profile-$integ$m" 40 python scripts/profile_trace.py --device cuda --integrator $integ --paths 65536 $flag \
    --out "$OUT/profile" > "$OUT/profile_$integ$m.txt" 2>&1
  head -5 "$OUT/profile_$integ$m.txt"
  pack
done
ls -la "$RESULTS/results.tar.gz"
