#!/usr/bin/env bash
# The fused denoiser alone, in one short call: scripts/check_denoise_fast_cuda.py on the
# variants of DENOISE_VARIANTS (default: the current default against the row-planar and
# symmetric ones), with the edge suite, per-level times, the CUDA graph and the torch
# paths, for about DEADLINE seconds. Outputs in $OUT (denoise_fast.txt, .json).
source scripts/gpu_lib.sh
LEFT=$(( ${DEADLINE:-300} - SECONDS - 20 ))
step check-denoise "$LEFT" python scripts/check_denoise_fast_cuda.py \
  --variants "$DENOISE_VARIANTS" \
  --budget-s "$LEFT" --compile-s 60 --edge-top 2 --out "$OUT/denoise_fast.json" > "$OUT/denoise_fast.txt" 2>&1
grep -v "^  \[" "$OUT/denoise_fast.txt" | tail -45
