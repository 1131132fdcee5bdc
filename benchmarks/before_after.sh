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
# <OUT>/{before,after}_{env,training}.json and prints a side-by-side summary. ENV_ARGS and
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
for side in before after; do
  if [ "$side" = before ]; then tree=$WT; else tree=$PWD; fi
  echo "== $side: bench_env"
  (cd "$tree" && PYTHONPATH="$tree" "$PY" benchmarks/bench_env.py ${ENV_ARGS:-} --out "$OUT/${side}_env.json")
  echo "== $side: bench_training --skip-stock"
  (cd "$tree" && PYTHONPATH="$tree" "$PY" benchmarks/bench_training.py --skip-stock ${TRAIN_ARGS:-} --out "$OUT/${side}_training.json")
done
"$PY" - "$OUT" <<'EOF'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
def load(side, what):
    return json.loads((out / f"{side}_{what}.json").read_text())
b, a = load("before", "env"), load("after", "env")
print("\n| simulator | before | after | after/before |\n|---|---|---|---|")
for rb, ra in zip(b["env_steps"], a["env_steps"], strict=True):
    print(f"| {rb['env']} {rb['agent']} steps/s | {rb['steps_per_s']:,.0f} | {ra['steps_per_s']:,.0f} | {ra['steps_per_s'] / rb['steps_per_s']:.3f} |")
for eb, ea in zip(b["evaluation"], a["evaluation"], strict=True):
    for key in ("seconds_with_reference", "seconds_reference_cached"):
        print(f"| evaluate {eb['policy']} {eb['scenario']} x{eb['n_episodes']}, {key} | {eb[key]:.2f} s | {ea[key]:.2f} s | {ea[key] / eb[key]:.3f} |")
tb, ta = load("before", "training"), load("after", "training")
print("\n| training (train steps/s) | before | after | after/before |\n|---|---|---|---|")
for net in ("cnn", "fcnn"):
    for key in ("double_dqn_train_steps_per_s", "double_dqn_compiled_train_steps_per_s",
                "double_dqn_autograd_train_steps_per_s", "eval_s"):
        if key in tb.get(net, {}) and key in ta.get(net, {}):
            x, y = tb[net][key], ta[net][key]
            print(f"| {net} {key} | {x:,.2f} | {y:,.2f} | {y / x:.3f} |")
EOF
echo "load average at end: $(cut -d' ' -f1-3 /proc/loadavg)"
