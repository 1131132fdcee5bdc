#!/usr/bin/env bash
# benchmarks/cpu_time.py for an earlier commit and for this checkout, alternating, in CPU time:
# a before/after that holds while training runs load the cores (see cpu_time.py).
#
#   benchmarks/cpu_time_ab.sh REF ROUNDS [cpu_time.py ARGS ...]
#   benchmarks/cpu_time_ab.sh 7c916d1 2 --kind double_dqn --net cnn --reps 3
#   benchmarks/cpu_time_ab.sh 7c916d1 2 --eval --net cnn --reps 3
#
# Prints one JSON line per tree and round (before first in odd rounds, after first in even
# ones). It runs at nice 19, so that it takes little from training runs: CPU time does not
# depend on the share of the cores a process gets.
set -euo pipefail
cd "$(dirname "$0")/.."
REF=$1
ROUNDS=$2
shift 2
PY=$(command -v "${PYTHON:-python}"); PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"
ROOT=$PWD
WT=$(mktemp -d)/before
git worktree add --detach "$WT" "$REF" > /dev/null
trap 'git worktree remove --force "$WT"' EXIT
for round in $(seq 1 "$ROUNDS"); do
  if [ $((round % 2)) -eq 1 ]; then order="$WT $PWD"; else order="$PWD $WT"; fi
  for tree in $order; do
    (cd "$tree" && nice -n 19 "$PY" "$ROOT/benchmarks/cpu_time.py" --tree "$tree" "$@" 2> /dev/null | tail -n 1)
  done
done
