"""Evaluate a policy on the fixed evaluation seeds: ``python -m truck_lanes.evaluate``.

Examples::

    python -m truck_lanes.evaluate policy=reference env=highway n_episodes=1000
    python -m truck_lanes.evaluate policy=stay env=overtake
    python -m truck_lanes.evaluate policy=random agent=agent2
    python -m truck_lanes.evaluate policy=results/runs/highway/agent2-cnn/seed0/final_model.zip
    python -m truck_lanes.evaluate policy=model.zip env=overtake safety=on
    python -m truck_lanes.evaluate policy=model.zip variant=standstill
    python -m truck_lanes.evaluate policy=ensemble.zip uncertainty=cv threshold=0.02
    python -m truck_lanes.evaluate policy=model.zip env=overtake safety=rules

A model is evaluated on the env it was trained on (docs/runs.md, "Evaluating a run"): the
spec in its zip, else ``run.json`` or ``.hydra/config.yaml`` beside it. ``env=`` and
``sim=`` apply on top; one that changes what the network sees is refused unless
``force=true``. ``variant=`` names a situation outside the training distribution
(docs/environments.md, "Situations outside training"), applied on top of all that.

Prints the paper's figures (p̂, p̃, action shares, the p̃ histogram, the reference's own p̂)
and writes a summary CSV (one row) and an ``..._episodes.csv`` (one row per seed): named
``out=``, else ``<out_dir>/eval_<policy>_<env>.csv`` with the model's run folder in the name,
where ``out_dir`` is ``outputs/evaluate`` (git ignores ``outputs/``); an existing file is
never overwritten.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from omegaconf import DictConfig

from truck_lanes.cli_common import (
    UserError,
    announce_compile,
    build_policy,
    check_env_name,
    check_safety,
    check_variant,
    check_writable_file,
    is_model_path,
    quiet_cli,
    quiet_defaults,
    quiet_hydra,
    resolve_env,
)
from truck_lanes.envs.evaluation import EVAL_SEED_BASE, PI_HIST_EDGES, EvalResult, evaluate
from truck_lanes.envs.safety import SafetyLayer
from truck_lanes.envs.truck_env import make_sim_params
from truck_lanes.sim.params import TRAIN_VARIANT
from truck_lanes.sim.validation import ParamError, check_range

__all__ = ["EvaluateConfig", "main", "output_paths", "run"]


@dataclass
class EvaluateConfig:
    """Command-line fields of ``truck_lanes.evaluate``; a typo fails at compose time."""

    policy: str = "reference"
    """``reference``, ``stay``, ``random``, ``scripted`` or a path to a trained model ``.zip``."""
    env: str | None = None
    """``highway``, ``overtake`` or ``crossing``; default: the model's scenario, else
    highway."""
    agent: str | None = None
    """Action space of ``policy=random`` (``agent1``/``agent2``, default agent2)."""
    sim: dict[str, Any] = field(default_factory=dict)
    """SimParams overrides, on top of a model's training env, e.g. {idm: {T: 1.2}}."""
    variant: str = TRAIN_VARIANT
    """Situation: ``train`` (the training distribution), or outside it: ``standstill``,
    ``fast_cars`` (highway), ``fast_oncoming``, ``oncoming_platoon`` (overtake)."""
    force: bool = False
    """Evaluate even when env/sim change what the model sees (its observation)."""
    n_episodes: int = 1000
    """Evaluation episodes."""
    seed_base: int = EVAL_SEED_BASE
    """First evaluation seed; episode i uses ``seed_base + i``."""
    out_dir: str = "outputs/evaluate"
    """Where the CSV files go (relative to the current folder; git ignores ``outputs/``)."""
    out: str | None = None
    """The summary CSV's path (``..._episodes.csv`` goes beside it); default: a name made
    from the policy and env in ``out_dir``, never one that exists."""
    progress: bool = True
    """Show a progress line on a terminal."""
    safety: str = "off"
    """The safety layer under the policy (docs/safety.md): ``off``, ``on`` (the lookahead
    shield) or ``rules`` (the rule layer)."""
    uncertainty: str | None = None
    """An ensemble model's rule: ``mean`` (highest mean Q) or ``cv`` (the c_v rule with its
    fallback, docs/ensemble.md); default: the mean Q."""
    threshold: float = 0.02
    """The ``cv`` rule's largest coefficient of variation of an action [-]."""
    # No run folder, .hydra/ or log files for this command: it writes only its CSV files.
    defaults: list[Any] = field(default_factory=quiet_defaults)
    hydra: Any = field(default_factory=quiet_hydra)


def output_paths(cfg: EvaluateConfig | DictConfig, scenario: str) -> tuple[Path, Path]:
    """The summary and episodes CSV paths; no existing file is ever chosen.

    Raises:
        UserError: ``out=`` names an existing file or a file that is no ``.csv``.
    """
    if cfg.out:
        summary = Path(cfg.out)
        if summary.suffix.lower() != ".csv":
            raise ParamError(f"out={cfg.out!r} is not allowed: choose a name ending in .csv")
        episodes = summary.with_name(summary.stem + "_episodes.csv")
        for p in (summary, episodes):
            if p.exists():
                raise UserError(f"out={cfg.out!r}: {p} exists; choose another name or delete it")
        return summary, episodes
    if is_model_path(cfg.policy):
        model = Path(cfg.policy).resolve()
        # Up to three folders of the run (env, agent-net, seed), never the root's "/".
        run = [p for p in model.parent.parts[-3:] if p != model.anchor]
        name = "_".join([*run, model.stem])
        if cfg.uncertainty:
            name += f"_{cfg.uncertainty}" + (
                f"{cfg.threshold:g}" if cfg.uncertainty == "cv" else ""
            )
    else:
        name = cfg.policy if cfg.policy != "random" else f"random-{cfg.agent or 'agent2'}"
    # A file name, whatever the folders were called: no separator, nothing a shell quotes.
    name = re.sub(r"[^\w.+-]+", "-", name).strip("-") or "model"
    out = Path(cfg.out_dir)
    where = scenario if cfg.variant == TRAIN_VARIANT else f"{scenario}-{cfg.variant}"
    stem, n = f"eval_{name}_{where}", 1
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
    check_env_name(cfg.env)
    check_range(cfg.n_episodes >= 1, "n_episodes", ">= 1", cfg.n_episodes)
    check_range(cfg.seed_base >= 0, "seed_base", ">= 0 (gymnasium's seeds)", cfg.seed_base)
    scenario, sim = resolve_env(cfg.policy, cfg.env, cfg.agent, cfg.sim, cfg.force)
    check_variant(scenario, cfg.variant)
    check_safety(scenario, cfg.safety)
    params = make_sim_params(scenario, sim, cfg.variant)
    policy = build_policy(
        cfg.policy, scenario, cfg.agent, uncertainty=cfg.uncertainty, threshold=cfg.threshold
    )
    rule_policy = policy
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
        policy,
        scenario,
        cfg.n_episodes,
        sim=params,
        seed_base=cfg.seed_base,
        progress=cfg.progress,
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
        "variant": cfg.variant,
        "safety": cfg.safety,
        "uncertainty": cfg.uncertainty or "",
        "threshold": cfg.threshold if cfg.uncertainty == "cv" else "",
        "reference_collision_free": result.reference_collision_free,
        **result.as_row(),
    }
    per_episode: dict[str, Any] = {}
    fallbacks = getattr(rule_policy, "fallbacks", None)
    if fallbacks is not None and len(fallbacks) == cfg.n_episodes:
        per_episode = {"fallbacks": fallbacks, "max_cv": rule_policy.max_cv}  # type: ignore[attr-defined]
        row["fallbacks_per_episode"] = float(np.mean(fallbacks))
        row["episodes_with_fallback"] = float(np.mean(fallbacks > 0))
        print(
            f"  fallbacks / ep. {row['fallbacks_per_episode']:.3f} "
            f"(in {100 * row['episodes_with_fallback']:.1f} % of the episodes)"
        )
    pd.DataFrame([row]).to_csv(summary_path, index=False)
    ep = result.episodes
    columns = {
        "seed": ep.seeds,
        "distance": ep.distance,
        "mean_speed": ep.mean_speed,
        "performance_index": result.pi,
        "collision": ep.collided,
        "off_road": ep.off_road,
        "near_collisions": ep.near_collisions,
        **per_episode,
    }
    if ep.forced_braking is not None:
        columns["forced_braking"] = ep.forced_braking
    pd.DataFrame(columns).to_csv(episodes_path, index=False)
    print(f"wrote {summary_path} and {episodes_path}")
    return result


main = quiet_cli("evaluate_config", EvaluateConfig, run, __doc__)
"""Entry point (``truck-lanes-evaluate``): see the module docstring."""


if __name__ == "__main__":
    main()
