#!/usr/bin/env bash
# Everything this project measures on one GPU, shortened to fit one call of the device
# budget (about 6.5 minutes): the denoiser's fast-path check (the variants with a runtime
# tap loop first: the unrolled ones compile for ~50 s each), time per stage of naive and
# nee (against the tree in .baseline/ when it is there: `git archive REV torchpt
# scripts/bench_render.py | tar -x -C .baseline`), NEE vs naive on the three target scenes and accelerator throughput. The longer scripts (gpu_accel_denoise.sh,
# gpu_render_nee.sh) run more.
source scripts/gpu_lib.sh
# Only a few files come back from the device, so the outputs are written elsewhere and
# packed into $OUT/results.tar.gz after every step (a timeout keeps what was done).
RESULTS=$OUT
OUT=$(mktemp -d)/run
mkdir -p "$OUT"
pack() { tar -czf "$RESULTS/results.tar.gz" -C "$OUT" . 2>/dev/null; }
DENOISE_VARIANTS=${DENOISE_VARIANTS:-il-vec-8x32w4-dyn,il-8x32w4-dyn,il-vec-8x16w4-dyn,il-vec-8x32w8-dyn}
step bench-nee 120 python -m torchpt bench --config configs/bench/gpu-nee.yaml --out "$OUT/gpu-nee" --no-plots \
  --variants naive nee nee+denoise \
  > "$OUT/bench_nee.txt" 2>&1
grep -v "spp " "$OUT/bench_nee.txt" | tail -12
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
step check-denoise-fast 160 python scripts/check_denoise_fast_cuda.py --variants "$DENOISE_VARIANTS" \
  --budget-s 150 --compile-s 40 --out "$OUT/denoise_fast.json" > "$OUT/denoise_fast.txt" 2>&1
sed -n '/^## summary/,$p' "$OUT/denoise_fast.txt" | head -30
pack
step bench-accel-w4 20 python scripts/bench_accel.py --device cuda --quick --meshes dragon_871k \
  --backends torch_sweep,torch_wavefront --width 4 --out "$OUT/bench_accel_cuda_w4.json" > "$OUT/bench_accel_w4.txt" 2>&1
grep -hE "^\| dragon" "$OUT/bench_accel_w4.txt"
pack
ls -la "$RESULTS/results.tar.gz"
