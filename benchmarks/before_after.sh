#!/usr/bin/env bash
# The simulator and training benchmarks of an earlier commit and of this checkout, run one
# after the other in one call on the same machine, so that their figures can be compared.
#
#   benchmarks/before_after.sh [REF] [OUT]      # defaults: 7c916d1 (envs 0.2, before the
#                                               # code-health and rollout changes), results/benchmarks/before_after
#
# Each tree is timed with its own copy of bench_env.py and bench_training.py (the protocol of
# each script is that of its commit; the training bench skips stock SB3, which did not change).
# The earlier commit is checked out into a temporary git worktree and imported through
# PYTHONPATH with this checkout's Python, so both use the same installed libraries. Writes
# <OUT>/{before,after}_{env,training}_<round>.json and prints a side-by-side summary. ROUNDS
# (default 3) alternates the trees that many times; SKIP_ENV=1 leaves out bench_env. ENV_ARGS and
# TRAIN_ARGS add arguments to the two scripts (e.g. a quick check:
# ENV_ARGS="--steps 2000 --episodes 20" TRAIN_ARGS="--nets cnn --steps 100").
set -euo pipefail
cd "$(dirname "$0")/.."
REF=${1:-7c916d1}
OUT=${2:-results/benchmarks/before_after}
PY=$(command -v "${PYTHON:-python}"); PY="$(cd "$(dirname "$PY")" && pwd)/$(basename "$PY")"
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
WT=$(mktemp -d)/before
git worktree add --detach "$WT" "$REF" > /dev/null
trap 'git worktree remove --force "$WT"' EXIT
echo "before: $REF ($(git -C "$WT" log -1 --format=%h)), after: $(git rev-parse --short HEAD)$(git diff --quiet || echo +changes)"
echo "load average at start: $(cut -d' ' -f1-3 /proc/loadavg)"
# Each side must time its own package, not an installed (e.g. editable) copy of another tree.
for tree in "$WT" "$PWD"; do
  where=$(cd "$tree" && PYTHONPATH="$tree" "$PY" -c 'import truck_lanes; print(truck_lanes.__file__)')
  case "$where" in
    "$tree"/*) echo "$tree imports $where" ;;
    *) echo "error: with PYTHONPATH=$tree, truck_lanes comes from $where" >&2; exit 1 ;;
  esac
done
# Single runs on a shared or virtual machine differ by 10-20 % from one to the next (a 512x512
# sgemm alone moved by 8 % between two runs here), so the trees alternate ROUNDS times and
# the summary gives the median ratio and its range over the rounds.
# The order alternates too (before, after; after, before; ...): a tree always timed first
# would carry any drift within a round as a difference between the trees.
ROUNDS=${ROUNDS:-3}
for round in $(seq 1 "$ROUNDS"); do
  if [ $((round % 2)) -eq 1 ]; then order="before after"; else order="after before"; fi
  for side in $order; do
    if [ "$side" = before ]; then tree=$WT; else tree=$PWD; fi
    if [ -z "${SKIP_ENV:-}" ]; then
      echo "== round $round, $side: bench_env"
      (cd "$tree" && PYTHONPATH="$tree" "$PY" benchmarks/bench_env.py ${ENV_ARGS:-} --out "$OUT/${side}_env_$round.json")
    fi
    echo "== round $round, $side: bench_training --skip-stock"
    (cd "$tree" && PYTHONPATH="$tree" "$PY" benchmarks/bench_training.py --skip-stock ${TRAIN_ARGS:-} --out "$OUT/${side}_training_$round.json")
  done
done
"$PY" - "$OUT" "$ROUNDS" <<'EOF'
import json, statistics, sys
from pathlib import Path
out, rounds = Path(sys.argv[1]), int(sys.argv[2])
def load(side, what, r):
    path = out / f"{side}_{what}_{r}.json"
    return json.loads(path.read_text()) if path.exists() else None
def row(name, before, after, fmt):
    ratios = [a / b for b, a in zip(before, after, strict=True)]
    spread = f"{min(ratios):.3f}-{max(ratios):.3f}" if len(ratios) > 1 else "-"
    print(f"| {name} | {fmt(statistics.median(before))} | {fmt(statistics.median(after))} | "
          f"{statistics.median(ratios):.3f} | {spread} |")
head = "| {} | before (median) | after (median) | after/before (median of rounds) | range |\n|---|---|---|---|---|"
env = [(load("before", "env", r), load("after", "env", r)) for r in range(1, rounds + 1)]
if all(b and a for b, a in env):
    print(f"\nsimulator, {rounds} rounds\n" + head.format("simulator"))
    for i, rb in enumerate(env[0][0]["env_steps"]):
        row(f"{rb['env']} {rb['agent']} steps/s", [b["env_steps"][i]["steps_per_s"] for b, _ in env],
            [a["env_steps"][i]["steps_per_s"] for _, a in env], lambda x: f"{x:,.0f}")
    for i, eb in enumerate(env[0][0]["evaluation"]):
        for key in ("seconds_with_reference", "seconds_reference_cached"):
            row(f"evaluate {eb['policy']} {eb['scenario']} x{eb['n_episodes']}, {key}",
                [b["evaluation"][i][key] for b, _ in env], [a["evaluation"][i][key] for _, a in env],
                lambda x: f"{x:.2f} s")
tr = [(load("before", "training", r), load("after", "training", r)) for r in range(1, rounds + 1)]
print(f"\ntraining (train steps/s), {rounds} rounds\n" + head.format("training"))
for net in ("cnn", "fcnn"):
    for key in ("double_dqn_train_steps_per_s", "double_dqn_compiled_train_steps_per_s",
                "double_dqn_autograd_train_steps_per_s", "eval_s"):
        if all(key in b.get(net, {}) and key in a.get(net, {}) for b, a in tr):
            row(f"{net} {key}", [b[net][key] for b, _ in tr], [a[net][key] for _, a in tr],
                lambda x: f"{x:,.2f}")
EOF
echo "load average at end: $(cut -d' ' -f1-3 /proc/loadavg)"
