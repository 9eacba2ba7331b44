#!/usr/bin/env bash
# Issue 3's two H100 targets in one call (about 8 minutes): the CUDA-graph API on the GPU
# (its tests), the four ways backend='compile' can build a level (torch path ≤ 5 ms),
# and the fused check for the default and the previous default (fused ≤ 0.5 ms: stage D
# replays the call through atrous_graph). Outputs are packed into $OUT/results.tar.gz
# after every step.
source scripts/gpu_lib.sh
pack_results
step pytest-cuda-denoise 100 python -m pytest -q -o addopts="" -m cuda tests/denoise/test_triton.py -p no:cacheprovider \
  -k "graph or counts" > "$OUT/pytest_cuda_denoise.txt" 2>&1
tail -3 "$OUT/pytest_cuda_denoise.txt"
pack
step bench-compile 250 python scripts/bench_denoise_compile.py --out "$OUT/denoise_compile.json" --timeout-s 200 \
  > "$OUT/denoise_compile.txt" 2>&1
tail -7 "$OUT/denoise_compile.txt"
pack
LEFT=$(( ${DEADLINE:-600} - SECONDS - 15 )); [ "$LEFT" -gt 170 ] && LEFT=170
step check-denoise 200 python scripts/check_denoise_fast_cuda.py --variants "${DENOISE_VARIANTS%%,rp-1x64*}" --edge-top 1 \
  --budget-s "$LEFT" --skip-compile --out "$OUT/denoise_fast.json" > "$OUT/denoise_fast.txt" 2>&1
sed -n '/^## D/,/^## E/p;/^## summary/,$p' "$OUT/denoise_fast.txt" | head -30
pack
