"""The shipped Agent2-CNN models under the lookahead shield, with a chosen set of futures.

Evaluates ``results/runs/<env>/agent2-cnn/seed*/final_model.zip`` with ``safety=on`` on the
1,000 fixed evaluation episodes, one model at a time, and writes one CSV row per model
(collision-free rate, p̃, interventions, wall time per decision). Run from the repository
root::

    python experiments/shield_futures.py --futures constant,top,bottom \\
        --out results/shield_futures/bottom.csv
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from truck_lanes.agents import load_policy
from truck_lanes.envs import SafetyLayer, SafetyParams, evaluate

ENVS = ("highway", "overtake")


def main() -> None:
    """Evaluate every matching model and write the CSV."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--futures", default="constant,top,bottom")
    ap.add_argument("--envs", default=",".join(ENVS))
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    params = SafetyParams(futures=tuple(args.futures.split(",")))
    rows = []
    for env in args.envs.split(","):
        for model in sorted(Path(f"results/runs/{env}/agent2-cnn").glob("seed*/final_model.zip")):
            layer = SafetyLayer(load_policy(model), params, mode="on")
            t0 = time.perf_counter()
            r = evaluate(layer, env, args.episodes)
            wall = time.perf_counter() - t0
            row = {
                "scenario": env,
                "model": str(model.parent.relative_to("results/runs")),
                "futures": args.futures,
                "episodes": r.n_episodes,
                "collision_free_%": 100 * r.collision_free,
                "performance_index": r.performance_index,
                "decisions": layer.interventions.decisions,
                "ms_per_decision": 1000 * wall / max(layer.interventions.decisions, 1),
                **{f"interventions/{k}": v for k, v in r.interventions.items()},
            }
            print(row, flush=True)
            rows.append(row)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


if __name__ == "__main__":
    main()
