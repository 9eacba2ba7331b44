#!/usr/bin/env bash
# The GPU suites, on a machine with one CUDA GPU:
#
#   bash scripts/gpu.sh SUITE...
#
#   tests    pytest -m "cuda and not slow": the CUDA tests (CPU == CUDA images, Triton
#            kernels, graphs), in three groups of files run side by side
#   accel    the CUDA tests of geometry/, then scripts/check_accel_cuda.py (Triton, torch
#            and brute force agree; throughput)
#   denoise  the CUDA tests of denoise/, then scripts/check_denoise_cuda.py (the fused
#            path against the torch path; timings)
#   render   torchpt bench render at 512², 16 spp (the defaults against the unfused torch
#            stages, the sort, compaction, fixed shapes); cornell against cornell_dragon through
#            the CLI where ../shared/scenes has them
#   nee      the matched pair: NEE against naive on cornell, both compile: true, read off
#            against naive-compile (about 5 minutes on a fresh machine, most of it the
#            16384-spp reference, which is cached in bench_out/reference_cache)
#   trace    torchpt bench trace of one 4M-path cornell batch per integrator, compiled:
#            the compacting loop, the fixed-shape loop and its CUDA graph
#   first    the first render of a fresh process against its second, with empty and then
#            warm kernel caches (cornell, cornell_dragon, cornell with accel: brute), and
#            the first fused denoiser call with empty caches; a table at the end
#   versus   torchpt against Mitsuba 3 at equal error (configs/bench/gpu-vs-mitsuba.yaml;
#            needs mitsuba importable)
#   view     the viewer's frames per second at 512² (beauty, denoised, orbit)
#   gradients scripts/bench_gradients.py at 256²: replay against autograd (and Mitsuba's
#            prb where mitsuba imports), two replay batch bounds
#   checks   accel and denoise without their pytest part (for after `tests`)
#   bench    render, nee and trace
#   perf     first, versus, view, gradients
#   all      tests, checks, bench, perf
#
# SCENES=DIR: the .txt scenes (default ../shared/scenes beside the checkout).
# Logs go to $OUT (default gpu_out), one file per step; a table of the steps' exit status
# and seconds is printed at the end, and the script exits 1 if a step failed. DEADLINE=S
# (seconds from the start) skips steps that would not finish in time and shortens the
# last one. The steps run in the checkout that holds this script, with it first on
# PYTHONPATH (../shared is beside the checkout).
set -u
if [ $# = 0 ]; then sed -n '2,/^set -u/p' "$0" | grep '^#' | sed 's/^# \{0,1\}//'; exit 2; fi
for s in "$@"; do
  case " tests accel denoise render nee trace first versus view gradients checks bench perf all " in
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
# -m overrides the default "not slow and not cuda"; the slow CUDA cases (compiled graph
# replays, a cold inductor compile each) run with: python -m pytest -m "cuda and slow" tests
PYTEST=(python -m pytest -q -m "cuda and not slow" -p no:cacheprovider --durations=10)

# The CUDA tests are bound by compiles on the host (Triton kernels, inductor graphs), one
# core each, so three pytest processes split the files and run side by side; the kernel
# caches on disk are shared, and what one group compiled the others find there.
# The last group is every other file, so a CUDA test added anywhere runs.
CUDA_GROUPS=("tests/core/test_cuda.py tests/core/test_gradients.py"
             "tests/core/test_cuda_graphs.py tests/core/test_first_render.py tests/view")
CUDA_GROUPS+=("tests $(for g in "${CUDA_GROUPS[@]}"; do for f in $g; do printf -- '--ignore=%s ' "$f"; done; done)")
suite_tests() {
  local i pids=() t0=$SECONDS limit=420
  if [ -n "${DEADLINE:-}" ] && [ $((DEADLINE - SECONDS)) -lt $limit ]; then limit=$((DEADLINE - SECONDS)); fi
  echo "=== pytest-cuda (${#CUDA_GROUPS[@]} groups side by side)"
  for i in "${!CUDA_GROUPS[@]}"; do
    # shellcheck disable=SC2086  # each group is a list of paths
    timeout "$limit" "${PYTEST[@]}" ${CUDA_GROUPS[$i]} > "$OUT/pytest-cuda-$i.txt" 2>&1 &
    pids+=($!)
  done
  for i in "${!pids[@]}"; do
    wait "${pids[$i]}"; local rc=$?
    [ $rc = 124 ] && rc="124 (timeout ${limit} s)"
    [ "$rc" = 5 ] && rc=0  # no test collected in this group (a CPU-only checkout, say)
    SUMMARY+=("pytest-cuda-$i|$rc|$((SECONDS - t0))")
    echo "--- group $i: ${CUDA_GROUPS[$i]}"; show "pytest-cuda-$i" 3
  done
}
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
SCENES=${SCENES:-../shared/scenes}
# first_run LABEL CACHE SCENE [args]: one fresh process with its kernel caches in CACHE.
first_run() {
  local label=$1 dir=$2 scene=$3; shift 3
  TRITON_CACHE_DIR=$dir/triton TORCHINDUCTOR_CACHE_DIR=$dir/inductor \
    step "first-$label-$(basename "$scene" .txt)" 120 python -m torchpt.bench.first_render "$scene" --device cuda \
    --label "$label" "$@"
  tail -1 "$OUT/first-$label-$(basename "$scene" .txt).txt" >> "$OUT/first_render.jsonl"
}
suite_first() {
  rm -f "$OUT/first_render.jsonl"
  local c
  for scene in "$SCENES/cornell.txt" "$SCENES/cornell_dragon.txt"; do
    [ -f "$scene" ] || { echo "no $scene: SCENES=DIR"; continue; }
    c=$(mktemp -d); first_run cold "$c" "$scene"; first_run warm "$c" "$scene" --sample-main-thread
  done
  c=$(mktemp -d); first_run cold-brute "$c" "$SCENES/cornell.txt" --accel brute
  c=$(mktemp -d)
  TRITON_CACHE_DIR=$c step first-denoise 300 python -c "
import time, torch
from torchpt.denoise import atrous
x = torch.rand(1, 3, 1080, 1920, device='cuda')
for label in ('first', 'second'):
    t0 = time.perf_counter(); atrous(x, x, x, albedo=x); torch.cuda.synchronize()
    print(f'denoise {label} call, 1080p, empty Triton cache: {time.perf_counter() - t0:.2f} s')"
  show first-denoise 2
  python - "$OUT/first_render.jsonl" <<'PY'
import json, sys
samples = []
print("| run | scene | accel | import s | first s | second s | penalty s | setup s (first / second) | Msamples/s 2nd |")
print("|---|---|---|---|---|---|---|---|---|")
for line in open(sys.argv[1]):
    try:
        r = json.loads(line)
    except ValueError:
        continue
    print(f"| {r['label']} | {r['scene']} | {r['accel']} | {r['import_s']:.2f} | {r['first_s']:.2f} | {r['second_s']:.2f} | "
          f"{r['penalty_s']:.2f} | {r['first_stages']['setup']:.2f} / {r['second_stages']['setup']:.2f} | "
          f"{r['second_msamples_per_s']:.1f} |")
    samples.append(r)
for r in samples:
    for name, on_stack, innermost in r.get("first_main_thread", [])[:20]:
        print(f"{r['label']} {r['scene']}, main thread in the first render: {on_stack:6.3f} s on the stack, "
              f"{innermost:6.3f} s innermost  {name}")
PY
}
suite_versus() {
  step versus 540 python -m torchpt bench --config configs/bench/gpu-vs-mitsuba.yaml --scene-dir "$SCENES" \
    --out "$OUT/versus"
  cat "$OUT/versus/versus/versus_mitsuba.md" 2>/dev/null || show versus 10
}
suite_view() {
  step view 240 python -m torchpt view cornell --device cuda --benchmark-frames 30 --resolution 512x512 \
    --benchmark-json "$OUT/view.json"
  show view 6
}
suite_gradients() {
  step gradients 400 python scripts/bench_gradients.py --device cuda --resolution 256 --mitsuba \
    --replay-paths 65536,1048576 --out "$OUT/gradients.json"
  show gradients 8
}
suite_bench() { suite_render; suite_nee; suite_trace; }
suite_perf() { suite_first; suite_versus; suite_view; suite_gradients; }
suite_all() { suite_tests; suite_checks; suite_bench; suite_perf; }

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
