"""Evaluate every archived model with its own observation, against its committed final row.

Usage (from the repository root)::

    python -m experiments.check_archive [ARCHIVE_RUNS] [--n-episodes 1000]

``ARCHIVE_RUNS`` defaults to ``results/archive/v0.1/runs``. Each run directory's
``.hydra/config.yaml`` names the scenario, the agent and the ``env.sim`` options its model was
trained with (for 0.1: ``obs_lane_flags: front_axle``, ``obs_distance: 200``). The model is
evaluated on the fixed evaluation episodes with exactly those options and compared with the
last row of the run's ``evaluations.csv``. A model reproduces its row exactly (``ok``) or
within ``--tolerance`` of p̃ with the same collision-free share (``~ok``): floating-point
reductions differ in their last bits between CPUs with different vector units (AVX-512 against
AVX2), which can move p̃ in its sixth decimal. Exits with status 1 if any model differs by more.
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
DEFAULT_TOLERANCE = 1e-4
"""Largest p̃ difference [-] accepted across CPUs (the tolerance of ``tests/test_archive.py``)."""


def verdict(
    committed: tuple[float, float], evaluated: tuple[float, float], tolerance: float
) -> str:
    """``ok`` (the same), ``~ok`` (p̃ within ``tolerance``) or ``DIFF``.

    Args:
        committed: the committed row's (collision-free share, p̃).
        evaluated: the fresh evaluation's (collision-free share, p̃).
        tolerance: the largest p̃ difference accepted [-].
    """
    if committed[0] != evaluated[0]:
        return "DIFF"
    gap = abs(committed[1] - evaluated[1])
    return "ok" if gap < 1e-9 else "~ok" if gap <= tolerance else "DIFF"


def check(run_dir: Path, n_episodes: int, tolerance: float) -> dict[str, object]:
    """One archived run: the committed final row beside a fresh evaluation of its model."""
    cfg = yaml.safe_load((run_dir / ".hydra" / "config.yaml").read_text())
    last = pd.read_csv(run_dir / "evaluations.csv").iloc[-1]
    policy = load_policy(run_dir / "final_model.zip")
    result = evaluate(policy, cfg["env"]["name"], n_episodes, sim=cfg["env"]["sim"])
    committed = (float(last["collision_free"]), float(last["performance_index"]))
    evaluated = (result.collision_free, result.performance_index)
    return {
        "run": str(run_dir),
        "steps": int(last["timesteps"]),
        "committed collision-free": float(last["collision_free"]),
        "evaluated collision-free": result.collision_free,
        "committed p̃": float(last["performance_index"]),
        "evaluated p̃": result.performance_index,
        "verdict": verdict(committed, evaluated, tolerance),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?", type=Path, default=DEFAULT_ROOT)
    ap.add_argument("--n-episodes", type=int, default=1000)
    ap.add_argument(
        "--tolerance",
        type=float,
        default=DEFAULT_TOLERANCE,
        help=f"largest p̃ difference accepted across CPUs (default {DEFAULT_TOLERANCE:g})",
    )
    args = ap.parse_args()
    if not args.root.is_dir():
        sys.exit(f"error: {args.root} is not a folder")
    if not args.tolerance >= 0:
        sys.exit(f"error: --tolerance must be >= 0, got {args.tolerance}")
    runs = sorted(p.parent for p in args.root.glob("*/*/*/final_model.zip"))
    rows = []
    for run_dir in runs:
        row = check(run_dir, args.n_episodes, args.tolerance)
        rows.append(row)
        print(
            f"{row['verdict']:<4} {row['run']}: collision-free "
            f"{row['evaluated collision-free']:.3f}"
            f" (committed {row['committed collision-free']:.3f}),"
            f" p̃ {row['evaluated p̃']:.4f} (committed {row['committed p̃']:.4f})"
        )
    exact = sum(r["verdict"] == "ok" for r in rows)
    bad = [r for r in rows if r["verdict"] == "DIFF"]
    print(
        f"{exact} of {len(rows)} archived models reproduce their final row exactly, "
        f"{len(rows) - len(bad) - exact} within {args.tolerance:g} of p̃, {len(bad)} differ"
    )
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
