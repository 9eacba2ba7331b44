#!/usr/bin/env bash
# One GPU call for the accelerators and the denoiser: CUDA tests, torch traversals vs
# Triton vs brute force, instanced vs flattened, accelerator throughput, and the
# denoiser's fast-path check (verifies and times every fused variant).
# Needs the carried .wheels and .shared folders (see scripts/gpu_env.sh).
source scripts/gpu_lib.sh
step check-denoise-fast 330 python scripts/check_denoise_fast_cuda.py --budget-s 240 --out "$OUT/denoise_fast.json" \
  > "$OUT/denoise_fast.txt" 2>&1
sed -n '/^## summary/,$p' "$OUT/denoise_fast.txt" | head -60
grep -E "last/first|compile:|eager|graph replay|Error" "$OUT/denoise_fast.txt" | head -20
step pytest-cuda 100 python -m pytest -q -o addopts="--import-mode=importlib" -m cuda tests/geometry tests/denoise \
  tests/core/test_cuda.py -p no:cacheprovider > "$OUT/pytest_cuda.txt" 2>&1; tail -4 "$OUT/pytest_cuda.txt"
step check-accel 80 python scripts/check_accel_cuda.py > "$OUT/check_accel.txt" 2>&1
grep -E "FAIL|PASS|Mrays|ms" "$OUT/check_accel.txt" | tail -25
