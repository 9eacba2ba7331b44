#!/usr/bin/env bash
# The GPU suites, on a machine with one CUDA GPU:
#
#   bash scripts/gpu.sh SUITE...
#
#   tests    pytest -m cuda: every CUDA test (CPU == CUDA images, Triton kernels, graphs)
#   accel    the CUDA tests of geometry/, then scripts/check_accel_cuda.py (Triton, torch
#            and brute force agree; throughput)
#   denoise  the CUDA tests of denoise/, then scripts/check_denoise_cuda.py (the fused
#            path against the torch path; timings)
#   render   torchpt bench render at 512², 16 spp; cornell against cornell_dragon through
#            the CLI where ../shared/scenes has them
#   nee      the matched pair: NEE against naive on cornell, both compile: true, read off
#            against naive-compile (about 5 minutes on a fresh machine, most of it the
#            16384-spp reference, which is cached in bench_out/reference_cache)
#   trace    torchpt bench trace of one 4M-path cornell batch per integrator, compiled:
#            the compacting loop, the fixed-shape loop and its CUDA graph
#   checks   accel and denoise without their pytest part (for after `tests`)
#   bench    render, nee and trace
#   all      tests, checks, bench
#
# Logs go to $OUT (default gpu_out), one file per step; a table of the steps' exit status
# and seconds is printed at the end, and the script exits 1 if a step failed. DEADLINE=S
# (seconds from the start) skips steps that would not finish in time and shortens the
# last one. The steps run in the checkout that holds this script, with it first on
# PYTHONPATH (../shared is beside the checkout).
set -u
if [ $# = 0 ]; then sed -n '2,/^set -u/p' "$0" | grep '^#' | sed 's/^# \{0,1\}//'; exit 2; fi
for s in "$@"; do
  case " tests accel denoise render nee trace checks bench all " in
    *" $s "*) ;;
    *) echo "gpu.sh: unknown suite '$s'; run it without arguments for the list" >&2; exit 2 ;;
  esac
done
OUT=${OUT:-gpu_out}
mkdir -p "$OUT" && OUT=$(cd "$OUT" && pwd) || exit 2
cd "$(dirname "$0")/.." || exit 2
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # this checkout's torchpt, installed or not
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null | head -1
python -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name() if torch.cuda.is_available() else 'no CUDA')"

SUMMARY=()
# step NAME LIMIT CMD...: run CMD with a time limit, its output in $OUT/NAME.txt.
step() {
  local name=$1 limit=$2; shift 2
  if [ -n "${DEADLINE:-}" ]; then
    local left=$((DEADLINE - SECONDS))
    if [ "$left" -lt 20 ]; then SUMMARY+=("$name|skipped|-"); echo "=== $name skipped: ${left} s left"; return 0; fi
    [ "$left" -lt "$limit" ] && limit=$left
  fi
  echo "=== $name"
  local t0=$SECONDS rc
  timeout "$limit" "$@" > "$OUT/$name.txt" 2>&1; rc=$?
  [ $rc = 124 ] && rc="124 (timeout ${limit} s)"
  SUMMARY+=("$name|$rc|$((SECONDS - t0))")
}
show() { tail -n "${2:-6}" "$OUT/$1.txt" 2>/dev/null; }
PYTEST=(python -m pytest -q -m cuda -p no:cacheprovider)  # -m cuda overrides the default "not cuda"

suite_tests() { step pytest-cuda 420 "${PYTEST[@]}" tests; show pytest-cuda 4; }
check_accel() { step check-accel 240 python scripts/check_accel_cuda.py; grep -E "PASS|FAIL|Mrays" "$OUT/check-accel.txt" 2>/dev/null | tail -20; }
check_denoise() { step check-denoise 300 python scripts/check_denoise_cuda.py; show check-denoise 20; }
suite_accel() { step pytest-cuda-geometry 240 "${PYTEST[@]}" tests/geometry; show pytest-cuda-geometry 3; check_accel; }
suite_denoise() { step pytest-cuda-denoise 240 "${PYTEST[@]}" tests/denoise; show pytest-cuda-denoise 3; check_denoise; }
suite_checks() { check_accel; check_denoise; }
suite_render() {
  step bench-render 200 python -m torchpt bench render --device cuda --resolution 512 --spp 16 --repeats 2 \
    --scenes cornell cornell-spheres --out "$OUT/render"
  grep "^|" "$OUT/bench-render.txt" 2>/dev/null
  for s in cornell cornell_dragon; do
    [ -f "../shared/scenes/$s.txt" ] || continue
    for rep in 1 2; do
      step "e2e-$s-$rep" 120 python -m torchpt render "../shared/scenes/$s.txt" --spp 64 --resolution 512x512 \
        --device cuda --out "$OUT/e2e" --no-progress --no-aovs
      echo "$s run $rep: $(tail -1 "$OUT/e2e-$s-$rep.txt" 2>/dev/null)"
    done
  done
}
suite_nee() {
  step bench-nee 420 python -m torchpt bench --config configs/bench/gpu-nee.yaml --scenes cornell \
    --variants naive-compile nee-compile --baseline naive-compile --no-plots --out "$OUT/nee"
  grep -v "spp " "$OUT/bench-nee.txt" 2>/dev/null | tail -8
}
suite_trace() {
  for integ in nee naive; do
    step "trace-$integ" 400 python -m torchpt bench trace --device cuda --scene cornell --integrator $integ \
      --paths 4194304 --compile --stages --out "$OUT/trace"
    grep -E "^(cornell|\[|device|stages|\|)" "$OUT/trace-$integ.txt" 2>/dev/null
  done
}
suite_bench() { suite_render; suite_nee; suite_trace; }
suite_all() { suite_tests; suite_checks; suite_bench; }

for s in "$@"; do "suite_$s"; done

echo
echo "| step | exit status | seconds |"
echo "|---|---|---:|"
failed=0
for row in "${SUMMARY[@]}"; do
  IFS='|' read -r n rc t <<< "$row"; echo "| $n | $rc | $t |"
  case $rc in 0|skipped) ;; *) failed=1 ;; esac
done
exit $failed
