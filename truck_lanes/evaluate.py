"""Evaluate a policy on the fixed evaluation seeds: ``python -m truck_lanes.evaluate``.

Examples::

    python -m truck_lanes.evaluate policy=reference env=highway n_episodes=1000
    python -m truck_lanes.evaluate policy=stay env=overtake
    python -m truck_lanes.evaluate policy=random agent=agent2
    python -m truck_lanes.evaluate policy=results/runs/highway/agent2-cnn/seed0/final_model.zip
    python -m truck_lanes.evaluate policy=model.zip env=overtake safety=on
    python -m truck_lanes.evaluate policy=model.zip env=overtake safety=rules

A model is evaluated on the env it was trained on (docs/runs.md, "Evaluating a run"): the
spec in its zip, else ``run.json`` or ``.hydra/config.yaml`` beside it. ``env=`` and
``sim=`` apply on top; one that changes what the network sees is refused unless
``force=true``.

Prints the paper's figures (p̂, p̃, action shares, the p̃ histogram, the reference's own p̂)
and writes a summary CSV (one row) and an ``..._episodes.csv`` (one row per seed): named
``out=``, else ``<out_dir>/eval_<policy>_<env>.csv`` with the model's run in the name; an
existing file is never overwritten.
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

from truck_lanes.cli_common import (
    UserError,
    announce_compile,
    build_policy,
    check_known_keys,
    check_writable_file,
    cli_main,
    describe_fields,
    is_model_path,
    quiet_defaults,
    quiet_hydra,
    report_user_errors,
    resolve_env,
)
from truck_lanes.envs.evaluation import EVAL_SEED_BASE, PI_HIST_EDGES, EvalResult, evaluate
from truck_lanes.envs.safety import MODES, SafetyLayer
from truck_lanes.envs.truck_env import SCENARIOS


@dataclass
class EvaluateConfig:
    """Command-line fields of ``truck_lanes.evaluate``; a typo fails at compose time."""

    policy: str = "reference"
    """``reference``, ``stay``, ``random`` or a path to a trained model ``.zip``."""
    env: str | None = None
    """``highway`` or ``overtake``; default: the model's scenario, else highway."""
    agent: str | None = None
    """Action space of ``policy=random`` (``agent1``/``agent2``, default agent2)."""
    sim: dict[str, Any] = field(default_factory=dict)
    """SimParams overrides, on top of a model's training env, e.g. {idm: {T: 1.2}}."""
    force: bool = False
    """Evaluate even when env/sim change what the model sees (its observation)."""
    n_episodes: int = 1000
    """Evaluation episodes."""
    seed_base: int = EVAL_SEED_BASE
    """First evaluation seed; episode i uses ``seed_base + i``."""
    out_dir: str = "."
    """Where the CSV files go (relative to the current folder)."""
    out: str | None = None
    """The summary CSV's path (``..._episodes.csv`` goes beside it); default: a name made
    from the policy and env in ``out_dir``, never one that exists."""
    progress: bool = True
    """Show a progress line on a terminal."""
    safety: str = "off"
    """The safety layer under the policy (docs/safety.md): ``off``, ``on`` (the lookahead
    shield) or ``rules`` (the rule layer)."""
    # No run folder, .hydra/ or log files for this command: it writes only its CSV files.
    defaults: list[Any] = field(default_factory=quiet_defaults)
    hydra: Any = field(default_factory=quiet_hydra)


_cs = ConfigStore.instance()
_cs.store(name="evaluate_config", node=EvaluateConfig)


def output_paths(cfg: EvaluateConfig | DictConfig, scenario: str) -> tuple[Path, Path]:
    """The summary and episodes CSV paths; no existing file is ever chosen.

    Raises:
        UserError: ``out=`` names an existing file or a file that is no ``.csv``.
    """
    if cfg.out:
        summary = Path(cfg.out)
        if summary.suffix.lower() != ".csv":
            raise UserError(f"out={cfg.out!r} must end in .csv")
        episodes = summary.with_name(summary.stem + "_episodes.csv")
        for p in (summary, episodes):
            if p.exists():
                raise UserError(f"out={cfg.out!r}: {p} exists; choose another name or delete it")
        return summary, episodes
    if is_model_path(cfg.policy):
        model = Path(cfg.policy)
        run = "_".join(model.resolve().parent.parts[-3:])
        name = f"{run}_{model.stem}"
    else:
        name = cfg.policy if cfg.policy != "random" else f"random-{cfg.agent or 'agent2'}"
    out = Path(cfg.out_dir)
    stem, n = f"eval_{name}_{scenario}", 1
    while True:
        tag = "" if n == 1 else f"-{n}"
        summary, episodes = out / f"{stem}{tag}.csv", out / f"{stem}{tag}_episodes.csv"
        if not summary.exists() and not episodes.exists():
            return summary, episodes
        n += 1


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
    """Evaluate, print the table and the histogram, and write the CSV files.

    Everything that can be checked (names, the env, the output files) is checked before
    the episodes run.
    """
    if cfg.env is not None and cfg.env not in SCENARIOS:
        raise ValueError(f"env={cfg.env!r} is not allowed: choose one of {', '.join(SCENARIOS)}")
    if cfg.n_episodes < 1:
        raise ValueError(f"n_episodes={cfg.n_episodes!r} is out of range: allowed >= 1")
    if cfg.safety not in MODES:
        raise ValueError(f"safety={cfg.safety!r} is not allowed: choose one of {', '.join(MODES)}")
    scenario, sim = resolve_env(cfg.policy, cfg.env, cfg.agent, cfg.sim, cfg.force)
    policy = build_policy(cfg.policy, scenario, cfg.agent)
    if cfg.out is None:
        out = Path(cfg.out_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(
                f"out_dir={cfg.out_dir!r} cannot be created ({exc.strerror or exc}); "
                "choose a folder you can write"
            ) from None
    summary_path, episodes_path = output_paths(cfg, scenario)
    check_writable_file(summary_path, "out")
    if cfg.safety != "off":
        policy = SafetyLayer(policy, mode=cfg.safety)
    announce_compile()
    result = evaluate(
        policy, scenario, cfg.n_episodes, sim=sim, seed_base=cfg.seed_base, progress=cfg.progress
    )
    print(result.table())
    print("  p̃ histogram:")
    print(text_histogram(result))
    row = {
        "policy": cfg.policy,
        "env": scenario,
        "agent": result.agent,
        "n_episodes": cfg.n_episodes,
        "seed_base": cfg.seed_base,
        "sim": repr(sim) if sim else "",
        "safety": cfg.safety,
        "reference_collision_free": result.reference_collision_free,
        **result.as_row(),
    }
    pd.DataFrame([row]).to_csv(summary_path, index=False)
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
    ).to_csv(episodes_path, index=False)
    print(f"wrote {summary_path} and {episodes_path}")
    return result


def help_text() -> str:
    """``--help``: what the command does and every field with its meaning."""
    doc = (__doc__ or "").strip()
    return (
        doc
        + "\n\nFields (key=default  meaning):\n"
        + "\n".join(describe_fields(EvaluateConfig, skip=("defaults", "hydra")))
        + "\n\n--debug (or HYDRA_FULL_ERROR=1) shows the full trace of an error."
    )


@hydra.main(version_base="1.3", config_path=None, config_name="evaluate_config")
def _hydra_main(cfg: DictConfig) -> None:
    def task() -> None:
        check_known_keys(cfg)
        run(cfg)

    report_user_errors(task)


def main() -> None:
    """Entry point (``truck-lanes-evaluate``): see the module docstring."""
    cli_main(_hydra_main, help_text)


if __name__ == "__main__":
    main()
