#!/usr/bin/env bash
# Instructions of the simulator workloads of benchmarks/instructions.py, for an earlier
# commit and for this checkout, counted by callgrind (load-independent; see that file).
#
#   benchmarks/instructions.sh [REF] [WORKLOAD ...]   # default 7c916d1 and the four below;
#   benchmarks/instructions.sh 7c916d1 "overtake 3000 env"   # about 5 min per workload and tree
#
# Prints one line per workload and tree, then the ratios after/before.
set -euo pipefail
cd "$(dirname "$0")/.."
REF=${1:-7c916d1}
shift || true
if [ $# -eq 0 ]; then
  set -- "overtake 100 eval" "highway 100 eval" "overtake 3000 env" "highway 3000 env"
fi
PY=$(command -v "${PYTHON:-python}"); PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"
WT=$(mktemp -d)/before
git worktree add --detach "$WT" "$REF" > /dev/null
trap 'git worktree remove --force "$WT"' EXIT
cp benchmarks/instructions.py "$WT/benchmarks/instructions.py"
LOG=$(mktemp -d)
for w in "$@"; do
  for side in before after; do
    if [ "$side" = before ]; then tree=$WT; else tree=$PWD; fi
    # The numba cache is filled outside valgrind, where compiling is fast.
    read -r scenario _ mode <<< "$w"
    (cd "$tree" && PYTHONPATH="$tree" "$PY" benchmarks/instructions.py "$scenario" 1 "$mode" > /dev/null)
    (cd "$tree" && TRUCK_LANES_CALLGRIND=1 PYTHONHASHSEED=0 PYTHONPATH="$tree" \
      valgrind --tool=callgrind --instr-atstart=no --callgrind-out-file=/dev/null \
      "$PY" benchmarks/instructions.py $w > "$LOG/$side.log" 2>&1)
    n=$(grep -oP 'Collected : \K[0-9]+' "$LOG/$side.log")
    echo "$w $side $n"
    eval "n_$side=$n"
  done
  echo "$w after/before $(awk "BEGIN {printf \"%.3f\", $n_after / $n_before}")"
done
