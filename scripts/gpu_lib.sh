# Sourced by the scripts/gpu_*.sh runners: the output folder, a prepared machine
# (carried wheels, ../shared), and `step NAME SECONDS CMD...` that times out and
# reports its exit status.
set -u
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONPATH=$PWD
bash scripts/gpu_env.sh > "$OUT/env.txt" 2>&1; tail -2 "$OUT/env.txt"
step() { local name=$1; shift; echo "=== $name"; timeout "$@"; echo "=== $name rc=$?"; }
