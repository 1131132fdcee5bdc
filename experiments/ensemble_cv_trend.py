"""How the ensemble's spread shrinks in training: ``python -m experiments.ensemble_cv_trend RUN``.

For each ``model_<steps>.zip`` of an ensemble run, the mean-Q policy drives ``--episodes``
fixed evaluation episodes on the highway; per decision, c_v of the executed action
(docs/ensemble.md). Prints a Markdown table: collision-free share, the median and 10th
percentile of c_v, and the shares of decisions at most 0.02 (the author's threshold) and 0.1.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from truck_lanes.agents import EnsembleDQN, UncertaintyPolicy, model_checkpoints
from truck_lanes.envs import evaluate


class RecordingPolicy(UncertaintyPolicy):
    """The mean-Q policy, keeping c_v of every executed action."""

    def __init__(self, model: EnsembleDQN) -> None:
        super().__init__(model, "mean")
        self.cvs: list[np.ndarray] = []

    def act(self, obs: np.ndarray, sim: Any = None, rows: np.ndarray | None = None) -> np.ndarray:
        actions = super().act(obs, sim, rows)
        self.cvs.append(self.last_cv.copy())
        return actions


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=200)
    args = ap.parse_args()
    print("| steps | collision-free | median c_v | 10th percentile | c_v ≤ 0.02 | c_v ≤ 0.1 |")
    print("|---|---|---|---|---|---|")
    for steps, path in sorted(model_checkpoints(args.run_dir)):
        policy = RecordingPolicy(EnsembleDQN.load(path, device="cpu"))
        result = evaluate(policy, "highway", args.episodes)
        cv = np.concatenate(policy.cvs)
        print(
            f"| {steps:,} | {result.collision_free:.3f} | {np.median(cv):.3f} "
            f"| {np.quantile(cv, 0.1):.3f} | {np.mean(cv <= 0.02):.3f} | {np.mean(cv <= 0.1):.3f} |"
        )


if __name__ == "__main__":
    main()
