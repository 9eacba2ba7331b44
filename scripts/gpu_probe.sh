#!/usr/bin/env bash
# One call (about 9 minutes on a fresh H100) for the three open GPU targets: the torch
# BVH with its slab test compiled (issue 4); NEE vs naive on cornell with and without
# `compile: true` (issue 6); the denoiser's planar runtime-loop variants against the
# default, with the compiled torch path (issue 3); Nsight Compute counters of two
# denoiser variants; then `scripts/profile_trace.py` on one NEE batch, its shadow rays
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
step check-denoise-fast 150 python scripts/check_denoise_fast_cuda.py \
  --variants il-8x32w4-dyn,pl-4x32w4-r4,pl-2x64w4-r4,pl-8x32w4-r2,il-4x32w4-r4,pl-1x128w4-r4,pl-8x32w4-dyn,pl-4x64w4-dyn \
  --budget-s 140 --compile-s 100 --edge-top 1 --out "$OUT/denoise_fast.json" > "$OUT/denoise_fast.txt" 2>&1
sed -n '/^## summary/,$p' "$OUT/denoise_fast.txt" | head -14; grep -A3 "^## E" "$OUT/denoise_fast.txt"
pack
# hardware counters of levels 0-4 of the third call (Nsight Compute; Firecracker machines)
for v in il-8x32w4-dyn pl-4x32w4-r4; do
  step "ncu-$v" 45 ncu --clock-control none -k regex:_level --launch-skip 10 --launch-count 5 \
    --section SpeedOfLight --section MemoryWorkloadAnalysis --section MemoryWorkloadAnalysis_Tables \
    --section WarpStateStats --section Occupancy --section LaunchStats \
    python scripts/ncu_denoise.py --variant $v > "$OUT/ncu_$v.txt" 2>&1
  grep -E "Duration|L1/TEX Hit|L2 Hit|Memory Throughput|Achieved Occupancy" "$OUT/ncu_$v.txt" | head -12
  pack
done
for run in nee:1 nee:0; do
  integ=${run%%:*}; m=${run##*:}; flag=""; [ -n "$m" ] && flag="--masked-shadows $m"
  step "profile-$integ$m" 40 python scripts/profile_trace.py --device cuda --integrator $integ --paths 65536 $flag \
    --out "$OUT/profile" > "$OUT/profile_$integ$m.txt" 2>&1
  head -5 "$OUT/profile_$integ$m.txt"
  pack
done
ls -la "$RESULTS/results.tar.gz"
