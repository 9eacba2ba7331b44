#!/usr/bin/env bash
# Everything this project measures on one GPU, in one call: correctness checks first,
# then the benchmarks. Results and logs go to $OUT (default ./gpu_out).
set -u
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONPATH=$PWD
bash scripts/gpu_env.sh 2>&1 | tee "$OUT/env.txt"
step() { echo "=== $1"; shift; timeout "$@"; echo "=== rc=$?"; }
{
step "pytest -m cuda" 240 python -m pytest -q -o addopts="" -m cuda tests/core/test_cuda.py tests/denoise -p no:cacheprovider
step "check_denoise_cuda" 120 python scripts/check_denoise_cuda.py
step "check_accel_cuda" 150 python scripts/check_accel_cuda.py
} 2>&1 | tee "$OUT/checks.txt" | grep -E "^===|PASS|FAIL|passed|failed|Error" | tail -40
{
step "bench_render" 200 python scripts/bench_render.py --device cuda --resolution 512 --spp 16 --repeats 1 --out "$OUT"
step "bench_denoise" 200 python scripts/bench_denoise.py --device cuda --quick --out "$OUT"
step "bench_accel" 240 python scripts/bench_accel.py --device cuda --quick --backends torch,triton --out "$OUT/bench_accel_cuda.json"
} > "$OUT/bench.txt" 2>&1
grep -E "^===|^\|" "$OUT/bench.txt" | tail -60
