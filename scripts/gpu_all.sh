#!/usr/bin/env bash
# What this project measures on one GPU, in one call: correctness checks first, then the
# render, denoiser and accelerator benchmarks. Logs and JSON go to $OUT (default ./gpu_out).
source scripts/gpu_lib.sh
{
step pytest-cuda 90 python -m pytest -q -o addopts="" -m cuda tests/core/test_cuda.py tests/denoise -p no:cacheprovider
step check-denoise 60 python scripts/check_denoise_cuda.py
step check-accel 80 python scripts/check_accel_cuda.py
} > "$OUT/checks.txt" 2>&1
grep -E "^===|FAIL|passed|failed|Error" "$OUT/checks.txt" | tail -25
step bench-render 70 python scripts/bench_render.py --device cuda --resolution 512 --spp 16 --repeats 2 \
  --scenes cornell cornell-spheres --out "$OUT" > "$OUT/bench_render.txt" 2>&1
grep "^|" "$OUT/bench_render.txt"
step bench-denoise 90 python -m torchpt.cli bench denoise --device cuda --out "$OUT" > "$OUT/bench_denoise.txt" 2>&1
tail -30 "$OUT/bench_denoise.txt"
step bench-accel 100 python scripts/bench_accel.py --device cuda --quick --backends torch,triton \
  --out "$OUT/bench_accel_cuda.json" > "$OUT/bench_accel.txt" 2>&1
grep -E "^\||rc=" "$OUT/bench_accel.txt" | tail -30
