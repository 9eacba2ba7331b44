#!/usr/bin/env bash
# One GPU call for the tracer: CUDA tests, end-to-end cornell vs cornell_dragon through
# the CLI, and next-event estimation against the naive tracer at equal time.
# Needs the carried .wheels and .shared folders (see scripts/gpu_env.sh).
source scripts/gpu_lib.sh
if [ "${SKIP_TESTS:-0}" != 1 ]; then
  step pytest-cuda 120 python -m pytest -q -o addopts="" -m cuda tests/core/test_cuda.py -p no:cacheprovider \
    > "$OUT/pytest_cuda.txt" 2>&1; tail -3 "$OUT/pytest_cuda.txt"
fi
# End to end, wall time of the whole command (load, BVH build, render, write), 512x512, 64 spp.
for s in cornell cornell_dragon; do
  for rep in 1 2; do
    t0=$(date +%s.%N)
    python -m torchpt render ../shared/scenes/$s.txt --spp 64 --resolution 512x512 --out "$OUT/e2e" \
      --no-progress --no-aovs > "$OUT/e2e_$s.txt" 2>&1
    echo "$s rep$rep rc=$? wall $(python -c "print(round($(date +%s.%N) - $t0, 2))") s; $(grep "render," "$OUT/e2e_$s.txt")"
  done
done
step bench-accel 90 python scripts/bench_accel.py --device cuda --quick --backends torch_sweep,torch_wavefront,triton \
  --width 8 --out "$OUT/bench_accel_cuda.json" > "$OUT/bench_accel.txt" 2>&1
grep -E "^\|" "$OUT/bench_accel.txt" | tail -30
step bench-render 100 python scripts/bench_render.py --device cuda --resolution 512 --spp 64 --repeats 2 \
  --variants sort+compact --scenes cornell cornell-spheres --out "$OUT" > "$OUT/bench_render.txt" 2>&1
grep "^|" "$OUT/bench_render.txt"
step bench-nee 330 python -m torchpt bench --config configs/bench/gpu-nee.yaml --out "$OUT/gpu-nee" --no-plots \
  > "$OUT/bench_nee.txt" 2>&1
tail -40 "$OUT/bench_nee.txt"
