# Sourced by the scripts/gpu_*.sh runners: the output folder, a prepared machine
# (carried wheels, ../shared), and `step NAME SECONDS CMD...` that times out and
# reports its exit status.
set -u
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONPATH=$PWD
bash scripts/gpu_env.sh > "$OUT/env.txt" 2>&1; tail -2 "$OUT/env.txt"
# DEADLINE (seconds after the start; unset: none) skips steps that would not finish in
# time and shortens the last one, so a call cut short by its limit keeps what it packed.
step() {
  local name=$1 limit=$2; shift 2
  if [ -n "${DEADLINE:-}" ]; then
    local left=$((DEADLINE - SECONDS))
    if [ "$left" -lt 20 ]; then echo "=== $name skipped: ${left} s left of DEADLINE"; return 0; fi
    [ "$left" -lt "$limit" ] && limit=$left
  fi
  echo "=== $name"; timeout "$limit" "$@"; echo "=== $name rc=$?"
}
# pack_results: from here on outputs go to a scratch folder and `pack` puts them all in
# $OUT/results.tar.gz (only a few files come back from the device; a timeout keeps what
# was packed).
pack_results() { RESULTS=$OUT; OUT=$(mktemp -d)/run; mkdir -p "$OUT"; }
pack() { tar -czf "$RESULTS/results.tar.gz" -C "$OUT" . 2>/dev/null; }
