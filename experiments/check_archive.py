"""Evaluate every archived model with its own observation, against its committed final row.

Usage (from the repository root)::

    python -m experiments.check_archive [ARCHIVE_RUNS] [--n-episodes 1000]

``ARCHIVE_RUNS`` defaults to ``results/archive/v0.1/runs``. Each run directory's
``.hydra/config.yaml`` names the scenario, the agent and the ``env.sim`` options its model was
trained with (for 0.1: ``obs_lane_flags: front_axle``, ``obs_distance: 200``). The model is
evaluated on the fixed evaluation episodes with exactly those options and compared with the
last row of the run's ``evaluations.csv``. Exits with status 1 if any model differs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
import yaml

from truck_lanes.agents import load_policy
from truck_lanes.envs import evaluate

DEFAULT_ROOT = Path("results/archive/v0.1/runs")


def check(run_dir: Path, n_episodes: int) -> dict[str, object]:
    """One archived run: the committed final row beside a fresh evaluation of its model."""
    cfg = yaml.safe_load((run_dir / ".hydra" / "config.yaml").read_text())
    last = pd.read_csv(run_dir / "evaluations.csv").iloc[-1]
    policy = load_policy(run_dir / "final_model.zip")
    result = evaluate(policy, cfg["env"]["name"], n_episodes, sim=cfg["env"]["sim"])
    same = (
        result.collision_free == last["collision_free"]
        and abs(result.performance_index - last["performance_index"]) < 1e-9
    )
    return {
        "run": str(run_dir),
        "steps": int(last["timesteps"]),
        "committed collision-free": float(last["collision_free"]),
        "evaluated collision-free": result.collision_free,
        "committed p̃": float(last["performance_index"]),
        "evaluated p̃": result.performance_index,
        "same": same,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?", type=Path, default=DEFAULT_ROOT)
    ap.add_argument("--n-episodes", type=int, default=1000)
    args = ap.parse_args()
    if not args.root.is_dir():
        sys.exit(f"error: {args.root} is not a folder")
    runs = sorted(p.parent for p in args.root.glob("*/*/*/final_model.zip"))
    rows = []
    for run_dir in runs:
        row = check(run_dir, args.n_episodes)
        rows.append(row)
        print(
            f"{'ok  ' if row['same'] else 'DIFF'} {row['run']}: collision-free "
            f"{row['evaluated collision-free']:.3f}"
            f" (committed {row['committed collision-free']:.3f}),"
            f" p̃ {row['evaluated p̃']:.4f} (committed {row['committed p̃']:.4f})"
        )
    bad = [r for r in rows if not r["same"]]
    print(f"{len(rows) - len(bad)} of {len(rows)} archived models reproduce their final row")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
