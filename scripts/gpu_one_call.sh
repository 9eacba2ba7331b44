#!/usr/bin/env bash
# What this project still has to measure on one GPU, in one call of the device budget
# (about 8 minutes on a fresh machine): NEE vs naive on cornell with and without
# `compile: true` (issue 6's target scene first), the other two NEE scenes, the
# denoiser's compiled torch path (its first call compiled for ~100 s on an H100) and the
# fused default, and time per stage of naive and nee (against the tree in .baseline/
# when it is there: `git archive REV torchpt scripts/bench_render.py | tar -x -C
# .baseline`). Only a few files come back from the device, so the outputs are written
# elsewhere and packed into $OUT/results.tar.gz after every step (a timeout keeps what
# was done). The longer scripts (gpu_accel_denoise.sh, gpu_render_nee.sh) run more.
source scripts/gpu_lib.sh
pack_results
step bench-nee-cornell 200 python -m torchpt bench --config configs/bench/gpu-nee.yaml --scenes cornell \
  --variants naive nee naive-compile nee-compile --out "$OUT/gpu-nee-cornell" --no-plots > "$OUT/bench_nee_cornell.txt" 2>&1
grep -v "spp " "$OUT/bench_nee_cornell.txt" | tail -8
pack
step bench-nee-others 100 python -m torchpt bench --config configs/bench/gpu-nee.yaml \
  --scenes cornell-spheres ../shared/scenes/cornell_bunny.txt --variants naive nee nee+denoise \
  --out "$OUT/gpu-nee-others" --no-plots > "$OUT/bench_nee_others.txt" 2>&1
grep -v "spp " "$OUT/bench_nee_others.txt" | tail -8
pack
step check-denoise-fast 160 python scripts/check_denoise_fast_cuda.py --variants il-8x32w4-dyn \
  --budget-s 150 --compile-s 120 --out "$OUT/denoise_fast.json" > "$OUT/denoise_fast.txt" 2>&1
sed -n '/^## E/,/^## F/p;/^## summary/,$p' "$OUT/denoise_fast.txt" | head -30
pack
for integ in naive nee; do
  step "stages-$integ" 12 python scripts/bench_render.py --device cuda --resolution 256 --spp 64 --scenes cornell \
    --variants sort+compact --integrator $integ --repeats 2 --out "$OUT/stages-$integ" > "$OUT/stages_$integ.txt" 2>&1
  tail -3 "$OUT/stages_$integ.txt" | head -1
  pack
  if [ -d .baseline/torchpt ]; then
    step "stages-$integ-baseline" 12 python .baseline/scripts/bench_render.py --device cuda \
      --resolution 256 --spp 64 --scenes cornell --variants sort+compact --integrator $integ --repeats 2 \
      --out "$OUT/stages-$integ-baseline" > "$OUT/stages_${integ}_baseline.txt" 2>&1
    tail -3 "$OUT/stages_${integ}_baseline.txt" | head -1
    pack
  fi
done
ls -la "$RESULTS/results.tar.gz"
