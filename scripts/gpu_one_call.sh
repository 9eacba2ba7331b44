#!/usr/bin/env bash
# Everything this project measures on one GPU, shortened to fit one call of the device
# budget (about 8 minutes): the denoiser's fast-path check, accelerator throughput,
# instanced vs flattened hits, CPU == CUDA images, render throughput, and NEE vs naive
# on cornell. The longer scripts (gpu_accel_denoise.sh, gpu_render_nee.sh) run more.
source scripts/gpu_lib.sh
step check-denoise-fast 200 python scripts/check_denoise_fast_cuda.py --budget-s 150 --compile-s 50 --out "$OUT/denoise_fast.json" \
  > "$OUT/denoise_fast.txt" 2>&1
sed -n '/^## summary/,$p' "$OUT/denoise_fast.txt" | head -50
step bench-nee 100 python -m torchpt bench --config configs/bench/gpu-nee.yaml --scenes cornell \
  --variants naive nee nee+denoise --out "$OUT/gpu-nee" --no-plots > "$OUT/bench_nee.txt" 2>&1
grep -v "spp " "$OUT/bench_nee.txt" | tail -25
step bench-accel 70 python scripts/bench_accel.py --device cuda --quick --meshes dragon_11k,dragon_202k,dragon_871k \
  --backends torch_sweep,triton --width 8 --out "$OUT/bench_accel_cuda.json" > "$OUT/bench_accel.txt" 2>&1
grep -E "^\|" "$OUT/bench_accel.txt" | tail -20
step check-instancing 40 python scripts/check_instancing_cuda.py > "$OUT/check_instancing.txt" 2>&1
tail -8 "$OUT/check_instancing.txt"
step pytest-cuda 45 python -m pytest -q -o addopts="--import-mode=importlib" -m cuda tests/core/test_cuda.py \
  -p no:cacheprovider > "$OUT/pytest_cuda.txt" 2>&1; tail -2 "$OUT/pytest_cuda.txt"
