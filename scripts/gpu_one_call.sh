#!/usr/bin/env bash
# What this project still has to measure on one GPU, in one call of the device budget
# (about 9 minutes on a fresh machine): NEE vs naive on cornell with and without
# `compile: true` (issue 6's target scene), the denoiser's fused default and torch paths
# (issue 3), then one traced 4M-path batch of each
# compiled integrator, per stage. Only a few files come back from the device, so the
# outputs are written elsewhere and packed into $OUT/results.tar.gz after every step (a
# timeout keeps what was done). The longer scripts (gpu_accel_denoise.sh,
# gpu_render_nee.sh) run more.
source scripts/gpu_lib.sh
pack_results
# NEE_VARIANTS="naive-compile nee-compile": the matched pair alone, for a short call.
step bench-nee-cornell 250 python -m torchpt bench --config configs/bench/gpu-nee.yaml --scenes cornell \
  --variants ${NEE_VARIANTS:-naive nee naive-compile nee-compile} --out "$OUT/gpu-nee-cornell" --no-plots > "$OUT/bench_nee_cornell.txt" 2>&1
grep -v "spp " "$OUT/bench_nee_cornell.txt" | tail -8
grep -h "compile: true failed" "$OUT/bench_nee_cornell.txt" | sort | uniq -c | head -5  # a graph that fell back
# the same points read off against naive-compile (both integrators compiled)
python - "$OUT/gpu-nee-cornell/points.json" <<'PY' 2>&1 | tee "$OUT/readoff_vs_naive_compile.txt"
import json, sys
from torchpt.bench.readoffs import readoffs
pts = json.load(open(sys.argv[1]))["points"]
for base in ("naive", "naive-compile"):
    for r in readoffs(pts, base):
        print(f"vs {base:14} {r['variant']:14} relMSE x lower at equal time {r['error_ratio']:6.2f}  "
              f"(baseline {r['baseline_spp']} spp, {r['baseline_time_s'] * 1e3:.1f} ms)")
PY
pack
LEFT=$(( ${DEADLINE:-400} - SECONDS - 15 )); [ "$LEFT" -gt 170 ] && LEFT=170
step check-denoise 200 python scripts/check_denoise_fast_cuda.py --variants "$DENOISE_VARIANTS" \
  --budget-s "$LEFT" --compile-s 60 --out "$OUT/denoise_fast.json" > "$OUT/denoise_fast.txt" 2>&1
sed -n '/^## D/,/^## F/p;/^## summary/,$p' "$OUT/denoise_fast.txt" | head -40
pack
for integ in nee naive; do
  step "prof-$integ" 75 python scripts/profile_trace.py --device cuda --scene cornell --integrator $integ \
    --paths 4194304 --compile --stages --out "$OUT/prof" > "$OUT/profile_$integ.txt" 2>&1
  grep -E "^(wall|device|sync)" "$OUT/profile_$integ.txt"
  pack
done
step pytest-cuda-sampling 45 python -m pytest -q -o addopts="" -m cuda tests/core/test_cuda.py -p no:cacheprovider \
  -k "compiled_random or gradients" > "$OUT/pytest_cuda_sampling.txt" 2>&1; tail -3 "$OUT/pytest_cuda_sampling.txt"
pack
# Last, with what time is left: the denoiser fit runs on CUDA (its scores use the fused path).
step train-denoiser-cuda 60 python -m torchpt train-denoiser --device cuda --out "$OUT/train-denoiser" \
  --set data.resolution=64x64 --set data.reference_spp=256 --set train.steps=50 > "$OUT/train_denoiser.txt" 2>&1
tail -4 "$OUT/train_denoiser.txt"
pack
ls -la "$RESULTS/results.tar.gz"
