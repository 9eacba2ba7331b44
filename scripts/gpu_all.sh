#!/usr/bin/env bash
# What this project measures on one GPU. `gpu_all.sh checks` runs the correctness checks
# and the render benchmark; `gpu_all.sh bench` the denoiser and accelerator benchmarks.
# Results and logs go to $OUT (default ./gpu_out).
set -u
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONPATH=$PWD
bash scripts/gpu_env.sh > "$OUT/env_$1.txt" 2>&1; tail -2 "$OUT/env_$1.txt"
step() { echo "=== $1"; shift; timeout "$@"; echo "=== rc=$?"; }
if [ "$1" = checks ]; then
  {
  step "pytest -m cuda" 150 python -m pytest -q -o addopts="" -m cuda tests/core/test_cuda.py tests/denoise -p no:cacheprovider
  step "check_denoise_cuda" 90 python scripts/check_denoise_cuda.py
  step "check_accel_cuda" 100 python scripts/check_accel_cuda.py
  } > "$OUT/checks.txt" 2>&1
  grep -E "^===|PASS|FAIL|passed|failed|Error|error" "$OUT/checks.txt" | tail -40
  step "bench_render" 180 python scripts/bench_render.py --device cuda --resolution 512 --spp 16 --repeats 1 --out "$OUT" > "$OUT/bench_render.txt" 2>&1
  tail -20 "$OUT/bench_render.txt"
else
  step "bench_denoise" 200 python scripts/bench_denoise.py --device cuda --quick --out "$OUT" > "$OUT/bench_denoise.txt" 2>&1
  tail -45 "$OUT/bench_denoise.txt"
  step "bench_accel" 240 python scripts/bench_accel.py --device cuda --quick --backends torch,triton --out "$OUT/bench_accel_cuda.json" > "$OUT/bench_accel.txt" 2>&1
  tail -30 "$OUT/bench_accel.txt"
fi
