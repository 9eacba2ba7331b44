#!/usr/bin/env bash
# Issue 6's matched pair on one GPU: NEE against the naive tracer on cornell, both with
# `compile: true` (PART=bench, ~5 minutes on a fresh machine with its 16384-spp
# reference), and where a 4M-path batch of each spends its kernel time, under both
# dynamic-shape modes of the tracer's torch.compile (PART=profile, ~5 minutes).
# PART=kernels (~2 minutes): the CUDA tests of the Triton kernels and the compiled sphere
# tests, then scripts/bench_triton_launch.py (launch shapes on one batch's real rays).
#   PART=bench|profile|kernels|all  COMPILE_DYNAMIC=true|auto (the bench's mode)
#   PROFILE_MODES="true auto" (the dynamic modes PART=profile traces)  DEADLINE=seconds
# PART=all (~9 minutes): the four traces without per-stage timing, then the bench in the
# mode whose nee batch was faster.
source scripts/gpu_lib.sh
pack_results
PART=${PART:-bench}
# profiles LIMIT [--stages]: one traced 4M-path batch per integrator and dynamic mode.
profiles() {
  local limit=$1; shift
  for dyn in ${PROFILE_MODES:-true auto}; do
    for integ in nee naive; do
      local log="$OUT/profile_${integ}_${dyn}.txt"
      step "prof-$integ-$dyn" "$limit" python scripts/profile_trace.py --device cuda --scene cornell --integrator $integ \
        --paths 4194304 --compile --dynamic $dyn "$@" --out "$OUT/prof" > "$log" 2>&1
      grep -E "^(cornell|wall|device|stages)" "$log"
      awk '/Self CUDA time total/{n++} n==1' "$log" | grep -E "triton|_bvh" | head -6 | cut -c1-60,150-
      pack
    done
  done
}
if [ "$PART" = all ]; then
  profiles 70
  COMPILE_DYNAMIC=$(python - "$OUT/prof" <<'PY'
import json, sys
from pathlib import Path
w = {}
for dyn, tag in (("true", ""), ("auto", "_auto")):
    f = Path(sys.argv[1]) / f"profile_nee_compile{tag}.json"
    w[dyn] = json.loads(f.read_text())["wall_ms"] if f.exists() else float("inf")
print(min(w, key=w.get))
PY
)
  echo "bench mode: dynamic $COMPILE_DYNAMIC"
  PART=bench
fi
if [ "$PART" = kernels ]; then
  step pytest-cuda 120 python -m pytest -q -o addopts="" -m cuda tests/core/test_cuda.py -p no:cacheprovider \
    -k "sphere or fused_shadow" > "$OUT/pytest_cuda.txt" 2>&1; tail -3 "$OUT/pytest_cuda.txt"
  step launch-shapes 150 python scripts/bench_triton_launch.py --scene cornell --out "$OUT" > "$OUT/launch.txt" 2>&1
  cat "$OUT/launch.txt" | grep -v Warning | tail -12
  pack
elif [ "$PART" = bench ]; then
  DYN=${COMPILE_DYNAMIC:-true}
  step "bench-nee-cornell-$DYN" 320 python -m torchpt bench --config configs/bench/gpu-nee.yaml --scenes cornell \
    --variants naive-compile nee-compile --out "$OUT/gpu-nee-cornell-$DYN" --no-plots > "$OUT/bench_nee_cornell_$DYN.txt" 2>&1
  grep -v "spp " "$OUT/bench_nee_cornell_$DYN.txt" | tail -6
  grep "spp " "$OUT/bench_nee_cornell_$DYN.txt"
  grep -h "compile: true failed" "$OUT/bench_nee_cornell_$DYN.txt" | sort | uniq -c | head -5  # a graph that fell back
  python - "$OUT/gpu-nee-cornell-$DYN/points.json" <<'PY' 2>&1 | tee "$OUT/readoff_$DYN.txt"
import json, sys
from torchpt.bench.readoffs import readoffs, curve_points
pts = json.load(open(sys.argv[1]))["points"]
for r in readoffs(pts, "naive-compile"):
    print(f"vs naive-compile {r['variant']:14} relMSE x lower at equal time {r['error_ratio']:6.3f}  "
          f"(baseline {r['baseline_spp']} spp, {r['baseline_time_s'] * 1e3:.1f} ms)")
for v in ("naive-compile", "nee-compile"):
    c = curve_points(pts, "cornell", v)
    print(v, "fitted ms at 1 / 512 spp:", f"{c[0][0] * 1e3:.1f} / {c[-1][0] * 1e3:.1f}")
PY
  pack
else
  profiles 80 --stages
  step pytest-cuda 60 python -m pytest -q -o addopts="" -m cuda tests/core/test_cuda.py -p no:cacheprovider \
    -k "sphere or compiled_random" > "$OUT/pytest_cuda.txt" 2>&1; tail -3 "$OUT/pytest_cuda.txt"
  pack
fi
ls -la "$RESULTS/results.tar.gz"
