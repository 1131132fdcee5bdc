"""Baselines and the safety layer on the 1,000 evaluation episodes (docs/baselines.md).

Run (from the repository root)::

    python experiments/baselines.py [--episodes 1000] [--out results/baselines]
        [--models-only | --new-models | --render]

Evaluates, on both cases: the reference, ``stay``, the scripted drivers (Agent1-like,
Agent2-like), the lookahead planner (an oracle), and every shipped final model, each with the
safety layer off and on. Shipped models are the archived 0.1 runs
(``results/archive/v0.1/runs/*/*/*/final_model.zip``) and any 0.2 runs in ``results/runs/``;
each is evaluated with the ``env.sim`` options of its own ``.hydra/config.yaml``, and the layer
then senses what that model observes. Writes ``<out>.csv`` and ``<out>.md``.

``--models-only`` evaluates the shipped models again and keeps the other drivers' rows of the
existing ``<out>.csv`` (they do not depend on the models): after new training runs, this
refreshes the table in minutes instead of rerunning the planner. ``--new-models`` also keeps
the rows of the models that ``<out>.csv`` already has and evaluates only the shipped models
it lacks (a model's rows depend on nothing but its own files and the episodes). ``--render``
evaluates nothing and writes ``<out>.md`` again from ``<out>.csv``.

Besides the tables, ``<out>.md`` gives per envs version and per variant (``agent2-cnn``, the
seeds pooled) the failed episodes and the mean p̃ without and with the safety layer.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from truck_lanes.agents import load_policy
from truck_lanes.envs import (
    INTERVENTIONS,
    LookaheadPlanner,
    PlannerParams,
    Policy,
    SafetyLayer,
    ScriptedDriver,
    evaluate,
    make_policy,
)

MODEL_ROOTS = (Path("results/archive/v0.1/runs"), Path("results/runs"))
PLANNER_HORIZON = {"highway": 8.0, "overtake": 15.0}
"""[s]: 8 s covers a lane change and its pay-off; a pass of a slow car takes about 13 s."""


def scripted(scenario: str) -> list[tuple[Policy, str]]:
    """The drivers that are not trained models, with a note on each."""
    horizon = PLANNER_HORIZON[scenario]
    out: list[tuple[Policy, str]] = [
        (make_policy("reference", scenario), "reference"),
        (make_policy("stay", scenario), "scripted"),
        (ScriptedDriver("agent1"), "scripted, observation only"),
        (ScriptedDriver("agent2"), "scripted, observation only"),
        (LookaheadPlanner("agent2", PlannerParams(horizon=horizon)), "oracle planner"),
    ]
    if scenario == "highway":
        # Agent1's pass at IDM acceleration takes over 20 s: out of the overtaking horizon.
        out.append((LookaheadPlanner("agent1", PlannerParams(horizon=horizon)), "oracle planner"))
    return out


def models() -> list[tuple[Path, str, dict[str, Any]]]:
    """Every shipped final model, its name in the table, and its run's config."""
    found = []
    for root, version in zip(MODEL_ROOTS, ("0.1", "0.2"), strict=True):
        for path in sorted(root.glob("*/*/*/final_model.zip")):
            cfg = yaml.safe_load((path.parent / ".hydra" / "config.yaml").read_text())
            name = f"{version} {path.parent.parent.name}/{path.parent.name}"
            found.append((path, name, cfg))
    return found


def row(policy: Policy, scenario: str, n: int, sim: Any, kind: str, **extra: Any) -> dict:
    """One table row: the harness's figures plus the interventions by kind."""
    t0 = time.perf_counter()
    r = evaluate(policy, scenario, n, sim=sim)
    wall = time.perf_counter() - t0
    ep = r.episodes
    out = {
        "scenario": scenario,
        "policy": r.policy,
        "kind": kind,
        **extra,
        "episodes": n,
        "collision_free_%": 100 * r.collision_free,
        "collisions": int(ep.collided.sum()),
        "off_road": int(ep.off_road.sum()),
        "performance_index": r.performance_index,
        "mean_speed_m/s": r.mean_speed,
        "near_collisions_per_episode": r.near_collisions,
        "lane_change_share_%": 100
        * sum(v for k, v in r.action_shares.items() if k in ("left", "right")),
    }
    for k in INTERVENTIONS:
        out[f"interventions/{k}"] = r.interventions.get(k, np.nan)
    if isinstance(policy, LookaheadPlanner):
        out["ms_per_decision"] = 1000 * wall / max(policy.decisions, 1)
    out["wall_s"] = wall
    print(
        f"{scenario:8s} {r.policy:45s} p̂ {100 * r.collision_free:6.2f} %  p̃ "
        f"{r.performance_index:.4f}  {wall:6.1f} s",
        flush=True,
    )
    return out


def kept_driver_rows(csv: Path, episodes: int) -> dict[str, list[dict]]:
    """The rows of ``csv`` that are not trained models, per scenario (for ``--models-only``).

    Raises:
        SystemExit: If ``csv`` is missing, lacks a scenario's driver rows, or was made with
            another number of episodes.
    """
    if not csv.is_file():
        raise SystemExit(f"--models-only: {csv} does not exist; run without it first")
    old = pd.read_csv(csv)
    if "episodes" in old and set(old["episodes"].dropna()) != {episodes}:
        raise SystemExit(
            f"--models-only: {csv} was made with --episodes {sorted(set(old['episodes']))}, "
            f"not {episodes}; run without --models-only"
        )
    drivers = old[old["kind"] != "trained model"]
    out: dict[str, list[dict]] = {}
    for scenario in ("highway", "overtake"):
        part = drivers[drivers["scenario"] == scenario]
        if part.empty:
            raise SystemExit(f"--models-only: {csv} has no {scenario} driver rows")
        out[scenario] = [present(r) for r in part.to_dict("records")]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("results/baselines"))
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument(
        "--models-only",
        action="store_true",
        help="evaluate the shipped models; keep the other drivers' rows of <out>.csv",
    )
    mode.add_argument(
        "--new-models",
        action="store_true",
        help="as --models-only, but keep the rows of models <out>.csv already has",
    )
    mode.add_argument(
        "--render", action="store_true", help="evaluate nothing; rewrite <out>.md from <out>.csv"
    )
    args = ap.parse_args()
    csv = args.out.with_suffix(".csv")
    if args.render:
        if not csv.is_file():
            raise SystemExit(f"--render: {csv} does not exist; run without it first")
        args.out.with_suffix(".md").write_text(markdown(pd.read_csv(csv), args))
        print(f"wrote {args.out.with_suffix('.md')} from {csv}")
        return
    t0 = time.perf_counter()
    reuse = args.models_only or args.new_models
    kept = kept_driver_rows(csv, args.episodes) if reuse else {}
    evaluated = kept_model_rows(csv) if args.new_models else {}
    rows = []
    shipped = models()
    for scenario in ("highway", "overtake"):
        if reuse:
            rows.extend(kept[scenario])
        else:
            for policy, kind in scripted(scenario):
                for safety in (False, True):
                    if safety and isinstance(policy, LookaheadPlanner):
                        continue  # the oracle needs no layer; it is collision-free by search
                    pol: Policy = SafetyLayer(policy) if safety else policy
                    rows.append(row(pol, scenario, args.episodes, None, kind, safety=safety))
        for path, name, cfg in shipped:
            if cfg["env"]["name"] != scenario:
                continue
            if name in evaluated.get(scenario, {}):
                rows.extend(evaluated[scenario][name])
                continue
            sim = cfg["env"].get("sim") or None
            model = load_policy(path)
            model.name = name
            for safety in (False, True):
                pol = SafetyLayer(model) if safety else model
                rows.append(row(pol, scenario, args.episodes, sim, "trained model", safety=safety))
    wall = time.perf_counter() - t0
    df = pd.DataFrame(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(csv, index=False)
    args.out.with_suffix(".md").write_text(markdown(df, args))
    print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.md')} in {wall:.0f} s")


def markdown(df: pd.DataFrame, args: argparse.Namespace) -> str:
    """The tables of results/baselines.md.

    The times are the rows' own evaluation times (``wall_s``), so that ``--render`` and a run
    that reuses rows state the same figures.
    """
    cmd = f"python experiments/baselines.py --episodes {args.episodes} --out {args.out}"
    is_model = df["kind"] == "trained model"
    drivers_s = float(df.loc[~is_model, "wall_s"].sum())
    models_s = float(df.loc[is_model, "wall_s"].sum())
    made = (
        f"Made by `{cmd}`: {drivers_s:.0f} s of evaluation for the drivers' rows, "
        f"{models_s:.0f} s for the models' (`--models-only` and `--new-models` refresh only "
        "the models' rows)"
    )
    cols = [
        "policy",
        "safety",
        "collision_free_%",
        "collisions",
        "off_road",
        "performance_index",
        "mean_speed_m/s",
        "near_collisions_per_episode",
        *[f"interventions/{k}" for k in INTERVENTIONS],
    ]
    md = [
        "# Baselines and the safety layer\n",
        f"{made}. {args.episodes} evaluation episodes per row, the "
        "same seeds for every row. p̃ is p̃_o in the overtaking case. Interventions are per "
        "episode, by kind (docs/safety.md). The planner is an oracle (docs/baselines.md).\n",
    ]
    for scenario, part in df.groupby("scenario", sort=False):
        md.append(f"\n## {scenario}\n")
        md.append(part[cols].to_markdown(index=False, floatfmt=".3f"))
        trained = part[part["kind"] == "trained model"]
        for version in ("0.1", "0.2"):
            mine = trained[trained["policy"].str.startswith(f"{version} ")]
            if mine.empty:
                continue
            off, on = mine[~mine["safety"].astype(bool)], mine[mine["safety"].astype(bool)]
            md.append(
                f"\nTrained models of envs {version} ({len(off)}): {failed(off)} failed episodes "
                f"without the layer, {failed(on)} with it; mean p̃ "
                f"{off['performance_index'].mean():.4f} without, "
                f"{on['performance_index'].mean():.4f} with.\n"
            )
            md.extend(variant_lines(off, on))
        planners = part[part["ms_per_decision"].notna()] if "ms_per_decision" in part else []
        for _, p in getattr(planners, "iterrows", lambda: [])():
            md.append(
                f"\n{p['policy']}: {p['ms_per_decision']:.2f} ms per decision "
                f"(wall time over decisions, one batch), {p['wall_s']:.0f} s in all.\n"
            )
    return "\n".join(md) + "\n"


def failed(rows: pd.DataFrame) -> int:
    """Failed episodes (collisions and off-road ends) summed over the rows."""
    return int((rows["collisions"] + rows["off_road"]).sum())


def present(row: dict[str, Any]) -> dict[str, Any]:
    """A CSV row without its empty (NaN) cells, as :func:`row` would have made it."""
    return {k: v for k, v in row.items() if not (isinstance(v, float) and np.isnan(v))}


def variant_lines(off: pd.DataFrame, on: pd.DataFrame) -> list[str]:
    """Per variant (the seeds pooled): failed episodes and mean p̃ without and with the layer."""

    def variant(policy: pd.Series) -> pd.Series:
        # "0.2 agent2-cnn/seed3+safety" -> "agent2-cnn"
        return policy.str.split(" ", n=1).str[1].str.split("/").str[0]

    lines = []
    for name, o in off.groupby(variant(off["policy"]), sort=True):
        w = on[variant(on["policy"]) == name]
        lines.append(
            f"- {name} ({len(o)} models): failed episodes {failed(o)} → {failed(w)}, "
            f"collision-free {o['collision_free_%'].min():.1f}–{o['collision_free_%'].max():.1f} % "
            f"→ {w['collision_free_%'].min():.1f}–{w['collision_free_%'].max():.1f} %, "
            f"mean p̃ {o['performance_index'].mean():.3f} → {w['performance_index'].mean():.3f}"
        )
    return [*lines, ""] if lines else []


def kept_model_rows(csv: Path) -> dict[str, dict[str, list[dict]]]:
    """The trained models' rows of ``csv`` (for ``--new-models``): scenario → model → rows.

    A model's name is that of its row without the layer; its ``+safety`` row goes with it.
    """
    old = pd.read_csv(csv)
    out: dict[str, dict[str, list[dict]]] = {}
    for r in old[old["kind"] == "trained model"].to_dict("records"):
        name = str(r["policy"]).removesuffix("+safety")
        out.setdefault(str(r["scenario"]), {}).setdefault(name, []).append(present(r))
    return out


if __name__ == "__main__":
    main()
