#!/usr/bin/env bash
# On one GPU, in under 9 minutes on an H100: the CUDA tests of the first-render work,
# the first render of a fresh process with empty and with warm kernel caches (cornell,
# cornell_dragon, and cornell with the brute-force test instead of the Triton BVH), and
# the torchpt-against-Mitsuba table. Needs mitsuba importable for the last part.
#   bash scripts/gpu_perf.sh [SCENE_DIR]        (default ./.shared/scenes)
set -u
S=${1:-./.shared/scenes}
OUT=${OUT:-bench_out/gpu_perf}
mkdir -p "$OUT"; rm -f "$OUT/first_render.jsonl"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"
timeout 150 python -m pytest -m cuda -q -x -p no:cacheprovider tests/core/test_first_render.py \
  tests/core/test_cuda.py -k "first or matches_cpu or gradients or fused_shadow" 2>&1 | tail -4
first() {  # label cache-dir scene [args]: one fresh process, while the clock allows
  local label=$1 dir=$2 scene=$3; shift 3
  [ "$SECONDS" -lt 330 ] || { echo "skipped $label $scene: out of time"; return; }
  TRITON_CACHE_DIR=$dir/triton TORCHINDUCTOR_CACHE_DIR=$dir/inductor timeout 120 \
    python -m torchpt.bench.first_render "$scene" --label "$label" "$@" >> "$OUT/first_render.jsonl" \
    || echo "{\"label\": \"$label FAILED\", \"scene\": \"$scene\"}" >> "$OUT/first_render.jsonl"
}
C=$(mktemp -d); first cold "$C" "$S/cornell.txt"; first warm "$C" "$S/cornell.txt"
first warm-profiled "$C" "$S/cornell.txt" --profile
C=$(mktemp -d); first cold "$C" "$S/cornell_dragon.txt"; first warm "$C" "$S/cornell_dragon.txt"
C=$(mktemp -d); first cold-brute "$C" "$S/cornell.txt" --accel brute; first warm-brute "$C" "$S/cornell.txt" --accel brute
echo "first renders done at ${SECONDS} s"
# The table gets what is left of 535 s (its rows are written as they come).
timeout $((535 - SECONDS)) python -m torchpt bench --config configs/bench/gpu-vs-mitsuba.yaml --scene-dir "$S" \
  --out "$OUT/bench" 2>&1 | grep -v "^|" | tail -25
python - "$OUT" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(f"{sys.argv[1]}/first_render.jsonl")]
print("\n| run | scene | accel | spp | first s | second s | penalty s | first warm-up s | Msamples/s 2nd | load s |")
print("|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    if "first_s" not in r:
        print(f"| {r['label']} | {r['scene']} |"); continue
    print(f"| {r['label']} | {r['scene']} | {r['accel']} | {r['spp']} | {r['first_s']:.2f} | {r['second_s']:.2f} | "
          f"{r['penalty_s']:.2f} | {r['first_stages'].get('warmup', 0):.2f} | {r['second_msamples_per_s']:.1f} | "
          f"{r['load_s']:.1f} |")
for r in rows:
    if r.get("triton_precompile"):
        print(r["label"], r["scene"], "triton precompile s", r["triton_precompile"])
for r in rows:
    if "first_stages" in r and "intersect" in r["first_stages"]:
        print(r["label"], r["scene"], "first", r["first_stages"], "second", r["second_stages"])
PY
cat "$OUT/bench/versus/versus_mitsuba.md" 2>/dev/null || echo "no versus table"
