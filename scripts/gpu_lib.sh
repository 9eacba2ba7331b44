# Sourced by the scripts/gpu_*.sh runners: the output folder, a prepared machine
# (carried wheels, ../shared), and `step NAME SECONDS CMD...` that times out and
# reports its exit status.
set -u
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONPATH=$PWD
bash scripts/gpu_env.sh > "$OUT/env.txt" 2>&1; tail -2 "$OUT/env.txt"
step() { local name=$1; shift; echo "=== $name"; timeout "$@"; echo "=== $name rc=$?"; }
# pack_results: from here on outputs go to a scratch folder and `pack` puts them all in
# $OUT/results.tar.gz (only a few files come back from the device; a timeout keeps what
# was packed).
pack_results() { RESULTS=$OUT; OUT=$(mktemp -d)/run; mkdir -p "$OUT"; }
pack() { tar -czf "$RESULTS/results.tar.gz" -C "$OUT" . 2>/dev/null; }
