"""Evaluate a policy on the fixed evaluation seeds: ``python -m truck_lanes.evaluate``.

Examples::

    python -m truck_lanes.evaluate policy=reference env=highway n_episodes=1000
    python -m truck_lanes.evaluate policy=stay env=overtake
    python -m truck_lanes.evaluate policy=random agent=agent2
    python -m truck_lanes.evaluate policy=results/runs/highway/agent2-cnn/seed0/final_model.zip

Prints the paper's figures (p̂, p̃, action shares, the p̃ histogram, the reference's own p̂)
and writes ``<out_dir>/eval_<policy>_<env>.csv`` (one summary row) and
``..._episodes.csv`` (one row per seed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import pandas as pd
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig

from truck_lanes.cli_common import build_policy, quiet_defaults, quiet_hydra
from truck_lanes.envs.evaluation import EVAL_SEED_BASE, PI_HIST_EDGES, EvalResult, evaluate
from truck_lanes.envs.truck_env import SCENARIOS


@dataclass
class EvaluateConfig:
    """Command-line fields of ``truck_lanes.evaluate``; a typo fails at compose time."""

    policy: str = "reference"
    """``reference``, ``stay``, ``random`` or a path to a trained model ``.zip``."""
    env: str = "highway"
    """``highway`` or ``overtake``."""
    agent: str | None = None
    """Action space of ``policy=random`` (``agent1``/``agent2``, default agent2)."""
    n_episodes: int = 1000
    seed_base: int = EVAL_SEED_BASE
    """First evaluation seed; episode i uses ``seed_base + i``."""
    out_dir: str = "."
    """Where the CSV files go (relative to the current folder)."""
    progress: bool = True
    # No run folder, .hydra/ or log files for this command: it writes only its CSV files.
    defaults: list[Any] = field(default_factory=quiet_defaults)
    hydra: Any = field(default_factory=quiet_hydra)


_cs = ConfigStore.instance()
_cs.store(name="evaluate_config", node=EvaluateConfig)


def text_histogram(result: EvalResult, width: int = 40) -> str:
    """The p̃ histogram as text rows, empty bins at the ends left out."""
    counts = result.pi_histogram()
    nz = np.nonzero(counts)[0]
    if nz.size == 0:
        return ""
    lo, hi = nz[0], nz[-1]
    top = counts.max()
    rows = []
    for i in range(lo, hi + 1):
        bar = "#" * round(width * counts[i] / top)
        rows.append(f"  [{PI_HIST_EDGES[i]:.3f}, {PI_HIST_EDGES[i + 1]:.3f}) {counts[i]:5d} {bar}")
    return "\n".join(rows)


def run(cfg: EvaluateConfig | DictConfig) -> EvalResult:
    """Evaluate, print the table and the histogram, and write the CSV files."""
    if cfg.env not in SCENARIOS:
        raise ValueError(f"env={cfg.env!r} is not allowed: choose one of {', '.join(SCENARIOS)}")
    policy = build_policy(cfg.policy, cfg.env, cfg.agent)
    result = evaluate(
        policy, cfg.env, cfg.n_episodes, seed_base=cfg.seed_base, progress=cfg.progress
    )
    print(result.table())
    print("  p̃ histogram:")
    print(text_histogram(result))
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"eval_{Path(result.policy).stem}_{cfg.env}"
    row = {
        "policy": cfg.policy,
        "env": cfg.env,
        "agent": result.agent,
        "n_episodes": cfg.n_episodes,
        "seed_base": cfg.seed_base,
        "reference_collision_free": result.reference_collision_free,
        **result.as_row(),
    }
    pd.DataFrame([row]).to_csv(out / f"{stem}.csv", index=False)
    ep = result.episodes
    pd.DataFrame(
        {
            "seed": ep.seeds,
            "distance": ep.distance,
            "mean_speed": ep.mean_speed,
            "performance_index": result.pi,
            "collision": ep.collided,
            "off_road": ep.off_road,
            "near_collisions": ep.near_collisions,
        }
    ).to_csv(out / f"{stem}_episodes.csv", index=False)
    print(f"wrote {out / f'{stem}.csv'} and {out / f'{stem}_episodes.csv'}")
    return result


@hydra.main(version_base="1.3", config_path=None, config_name="evaluate_config")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (``truck-lanes-evaluate``): see the module docstring."""
    run(cfg)


if __name__ == "__main__":
    main()
