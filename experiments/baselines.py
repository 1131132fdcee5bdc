"""Baselines and the safety layers on the 1,000 evaluation episodes (docs/baselines.md).

Run (from the repository root)::

    python experiments/baselines.py [--episodes 1000] [--out results/baselines]
        [--seed-base N] [--modes off,rules,on] [--versions 0.1,0.2] [--keep CSV]
        [--no-planner] [--no-drivers] [--only TEXT] [--render]

Evaluates, on both cases: the reference, ``stay``, the scripted drivers (Agent1-like,
Agent2-like), the lookahead planner (an oracle), and every shipped final model, each under
every ``safety`` mode of ``--modes``: ``off`` (no layer), ``rules`` (the rule layer) and
``on`` (the lookahead shield; docs/safety.md). Shipped models are the archived 0.1 runs
(``results/archive/v0.1/runs/*/*/*/final_model.zip``) and the 0.2 runs in ``results/runs/``
whose model is committed; each is evaluated with the ``env.sim`` options of its own
``.hydra/config.yaml``, and the layers then sense what that model observes. Episode ``i``
has seed ``--seed-base + i`` (default the harness's fixed evaluation seeds). Writes
``<out>.csv`` and ``<out>.md``.

``--keep CSV`` takes every row of ``CSV`` made on the same episodes (same ``--episodes`` and
seed base) for the same policy and mode instead of evaluating it again: a row depends on
nothing but the policy, the layer and the episodes. Rows of a CSV written before the modes
existed read as ``safety`` False = ``off`` and True = ``rules`` (its ``+safety`` rows).
``--no-planner`` leaves the planners out, ``--no-drivers`` every row but the models'.
``--only TEXT`` evaluates only the rows whose policy name contains TEXT; every other row comes
from ``--keep`` or is left out (so that a new driver's rows join a table without evaluating
the rest again). The planners with the close-up searches run without a layer (their search
holds the shield's continuations). ``--render`` evaluates nothing and writes ``<out>.md``
again from ``<out>.csv``.

Besides the tables, ``<out>.md`` gives per envs version and per variant (``agent2-cnn``, the
seeds pooled) the failed episodes and the mean p̃ under each mode.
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
    EVAL_SEED_BASE,
    INTERVENTIONS,
    SHIELD_INTERVENTIONS,
    LookaheadPlanner,
    PlannerParams,
    Policy,
    SafetyLayer,
    ScriptedDriver,
    ceiling_params,
    evaluate,
    make_policy,
)

MODEL_ROOTS = (Path("results/archive/v0.1/runs"), Path("results/runs"))
PLANNER_HORIZON = {"highway": 8.0, "overtake": 15.0}
"""[s]: 8 s covers a lane change and its pay-off; a pass of a slow car takes about 13 s."""
MODES = ("off", "rules", "on")
KIND_COLUMNS = (*INTERVENTIONS, *SHIELD_INTERVENTIONS)


def scripted(scenario: str) -> list[tuple[Policy, str]]:
    """The drivers that are not trained models, with a note on each."""
    horizon = PLANNER_HORIZON[scenario]
    out: list[tuple[Policy, str]] = [
        (make_policy("reference", scenario), "reference"),
        (make_policy("stay", scenario), "scripted"),
        (ScriptedDriver("agent1"), "scripted, observation only"),
        (ScriptedDriver("agent2"), "scripted, observation only"),
        (LookaheadPlanner("agent2", PlannerParams(horizon=horizon)), "oracle planner"),
        (
            LookaheadPlanner("agent2", PlannerParams(horizon=horizon, search="shield")),
            "oracle planner, close-up search",
        ),
        (
            LookaheadPlanner(
                "agent2", ceiling_params(horizon), f"planner-agent2-{horizon:g}s-ceiling"
            ),
            "oracle planner, ceiling search",
        ),
    ]
    if scenario == "highway":
        # Agent1's pass at IDM acceleration takes over 20 s: out of the overtaking horizon.
        out.append((LookaheadPlanner("agent1", PlannerParams(horizon=horizon)), "oracle planner"))
    return out


def models(versions: tuple[str, ...] = ("0.1", "0.2")) -> list[tuple[Path, str, dict[str, Any]]]:
    """Every shipped final model of ``versions``, its name in the table, and its run's config."""
    found = []
    for root, version in zip(MODEL_ROOTS, ("0.1", "0.2"), strict=True):
        if version not in versions:
            continue
        for path in sorted(root.glob("*/*/*/final_model.zip")):
            cfg = yaml.safe_load((path.parent / ".hydra" / "config.yaml").read_text())
            name = f"{version} {path.parent.parent.name}/{path.parent.name}"
            found.append((path, name, cfg))
    return found


def layered(policy: Policy, mode: str) -> Policy:
    """``policy`` under the layer of ``mode`` (``off``: as it is)."""
    return policy if mode == "off" else SafetyLayer(policy, mode=mode)


def row(
    policy: Policy, scenario: str, n: int, sim: Any, kind: str, seed_base: int, **extra: Any
) -> dict:
    """One table row: the harness's figures plus the interventions by kind."""
    t0 = time.perf_counter()
    r = evaluate(policy, scenario, n, sim=sim, seed_base=seed_base)
    wall = time.perf_counter() - t0
    ep = r.episodes
    out = {
        "scenario": scenario,
        "policy": r.policy,
        "kind": kind,
        **extra,
        "episodes": n,
        "seed_base": seed_base,
        "collision_free_%": 100 * r.collision_free,
        "collisions": int(ep.collided.sum()),
        "off_road": int(ep.off_road.sum()),
        "performance_index": r.performance_index,
        "mean_speed_m/s": r.mean_speed,
        "near_collisions_per_episode": r.near_collisions,
        "lane_change_share_%": 100
        * sum(v for k, v in r.action_shares.items() if k in ("left", "right")),
    }
    for k in KIND_COLUMNS:
        out[f"interventions/{k}"] = r.interventions.get(k, np.nan)
    inner = policy.policy if isinstance(policy, SafetyLayer) else policy
    if isinstance(inner, LookaheadPlanner):
        out["ms_per_decision"] = 1000 * wall / max(ep.steps, 1)
    if isinstance(policy, SafetyLayer) and policy.mode == "on":
        out["shield_ms_per_decision"] = 1000 * wall / max(ep.steps, 1)
    failed_seeds = ep.seeds[ep.collided | ep.off_road]
    out["failed_seeds"] = " ".join(str(int(s)) for s in failed_seeds)
    out["wall_s"] = wall
    print(
        f"{scenario:8s} {r.policy:45s} p̂ {100 * r.collision_free:6.2f} %  p̃ "
        f"{r.performance_index:.4f}  {wall:6.1f} s",
        flush=True,
    )
    return out


def normalised(old: pd.DataFrame) -> pd.DataFrame:
    """Rows of any baselines CSV with ``safety`` as a mode and ``seed_base`` filled in.

    A CSV written before the modes existed has ``safety`` True/False: True was the rule
    layer, whose rows were named ``<policy>+safety``.
    """
    df = old.copy()
    if "seed_base" not in df:
        df["seed_base"] = EVAL_SEED_BASE
    df["seed_base"] = df["seed_base"].fillna(EVAL_SEED_BASE).astype(np.int64)
    legacy = {True: "rules", False: "off", "True": "rules", "False": "off"}
    df["safety"] = [legacy.get(v, v) for v in df["safety"]]
    df["policy"] = [
        p.removesuffix("+safety") + "+rules" if str(p).endswith("+safety") else p
        for p in df["policy"].astype(str)
    ]
    return df


def kept_rows(csv: Path | None, episodes: int, seed_base: int) -> dict[tuple[str, str, str], dict]:
    """Rows of ``csv`` made on the same episodes, by (scenario, policy, mode).

    Raises:
        SystemExit: ``csv`` is given but missing.
    """
    if csv is None:
        return {}
    if not csv.is_file():
        raise SystemExit(f"--keep: {csv} does not exist")
    df = normalised(pd.read_csv(csv))
    same = df[(df["episodes"] == episodes) & (df["seed_base"] == seed_base)]
    return {
        (str(r["scenario"]), str(r["policy"]), str(r["safety"])): present(r)
        for r in same.to_dict("records")
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("results/baselines"))
    ap.add_argument("--seed-base", type=int, default=EVAL_SEED_BASE)
    ap.add_argument(
        "--modes", default=",".join(MODES), help="comma-separated, in this order: off,rules,on"
    )
    ap.add_argument("--versions", default="0.1,0.2", help="envs versions of the models")
    ap.add_argument("--keep", type=Path, default=None, help="reuse the matching rows of CSV")
    ap.add_argument("--no-planner", action="store_true", help="leave the planner rows out")
    ap.add_argument("--no-drivers", action="store_true", help="only the trained models' rows")
    ap.add_argument(
        "--only", default="", help="evaluate only policies whose name contains this text"
    )
    ap.add_argument(
        "--render", action="store_true", help="evaluate nothing; rewrite <out>.md from <out>.csv"
    )
    args = ap.parse_args()
    modes = tuple(args.modes.split(","))
    if bad := [m for m in modes if m not in MODES]:
        raise SystemExit(f"--modes: {bad} not allowed: choose from {', '.join(MODES)}")
    csv = args.out.with_suffix(".csv")
    if args.render:
        if not csv.is_file():
            raise SystemExit(f"--render: {csv} does not exist; run without it first")
        args.out.with_suffix(".md").write_text(markdown(normalised(pd.read_csv(csv)), args))
        print(f"wrote {args.out.with_suffix('.md')} from {csv}")
        return
    t0 = time.perf_counter()
    kept = kept_rows(args.keep, args.episodes, args.seed_base)
    rows: list[dict] = []

    def add(policy: Policy, scenario: str, sim: Any, kind: str) -> None:
        searching = isinstance(policy, LookaheadPlanner) and policy.params.search == "shield"
        # That planner's search holds the shield's continuations: it runs without a layer.
        for mode in [m for m in modes if m == "off"] if searching else modes:
            pol = layered(policy, mode)
            key = (scenario, pol.name, mode)
            if key in kept:
                rows.append({**kept[key], "kept": True})
                continue
            if args.only not in pol.name:
                continue
            rows.append(row(pol, scenario, args.episodes, sim, kind, args.seed_base, safety=mode))
            # Written after every row: a run stopped part-way leaves its rows for --keep.
            args.out.parent.mkdir(parents=True, exist_ok=True)
            pd.DataFrame(rows).to_csv(csv.with_suffix(".partial.csv"), index=False)

    shipped = models(tuple(args.versions.split(",")))
    for scenario in ("highway", "overtake"):
        for policy, kind in [] if args.no_drivers else scripted(scenario):
            if args.no_planner and isinstance(policy, LookaheadPlanner):
                continue
            add(policy, scenario, None, kind)
        for path, name, cfg in shipped:
            if cfg["env"]["name"] != scenario:
                continue
            model = load_policy(path)
            model.name = name
            add(model, scenario, cfg["env"].get("sim") or None, "trained model")
    wall = time.perf_counter() - t0
    df = pd.DataFrame(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(csv, index=False)
    csv.with_suffix(".partial.csv").unlink(missing_ok=True)
    args.out.with_suffix(".md").write_text(markdown(df, args))
    print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.md')} in {wall:.0f} s")


def markdown(df: pd.DataFrame, args: argparse.Namespace) -> str:
    """The tables of ``<out>.md``.

    The times are the rows' own evaluation times (``wall_s``), so that ``--render`` and a run
    that keeps rows state the same figures.
    """
    seed_base = int(df["seed_base"].iloc[0]) if "seed_base" in df else EVAL_SEED_BASE
    cmd = (
        f"python experiments/baselines.py --episodes {args.episodes} --out {args.out}"
        + (f" --seed-base {seed_base}" if seed_base != EVAL_SEED_BASE else "")
        + (
            f" --modes {args.modes}"
            if getattr(args, "modes", ",".join(MODES)) != ",".join(MODES)
            else ""
        )
        + (
            f" --versions {args.versions}"
            if getattr(args, "versions", "0.1,0.2") != "0.1,0.2"
            else ""
        )
        + (f" --keep {args.keep}" if getattr(args, "keep", None) else "")
        + (" --no-planner" if getattr(args, "no_planner", False) else "")
        + (" --no-drivers" if getattr(args, "no_drivers", False) else "")
        + (f" --only {args.only}" if getattr(args, "only", "") else "")
    )
    is_model = df["kind"] == "trained model"
    kept_note = ""
    if "kept" in df and df["kept"].fillna(False).astype(bool).any():
        n_kept = int(df["kept"].fillna(False).astype(bool).sum())
        kept_note = (
            f" {n_kept} rows (`kept`) come from the `--keep` CSV, made on the same episodes by "
            "the same policies and layer code."
        )
    made = (
        f"Made by `{cmd}`: {float(df.loc[~is_model, 'wall_s'].sum()):.0f} s of evaluation for "
        f"the drivers' rows, {float(df.loc[is_model, 'wall_s'].sum()):.0f} s for the models'."
        + kept_note
    )
    kinds = [k for k in KIND_COLUMNS if f"interventions/{k}" in df]
    cols = [
        "policy",
        "safety",
        "collision_free_%",
        "collisions",
        "off_road",
        "performance_index",
        "mean_speed_m/s",
        "near_collisions_per_episode",
        *[f"interventions/{k}" for k in kinds],
    ]
    md = [
        "# Baselines and the safety layers\n",
        f"{made} {args.episodes} evaluation episodes per row, seeds {seed_base} + i, the "
        "same for every row. p̃ is p̃_o in the overtaking case. `safety`: off (no layer), "
        "rules (the rule layer), on (the lookahead shield). Interventions are per episode, by "
        "kind (docs/safety.md). The planner is an oracle (docs/baselines.md).\n",
    ]
    for scenario, part in df.groupby("scenario", sort=False):
        md.append(f"\n## {scenario}\n")
        md.append(part[[c for c in cols if c in part]].to_markdown(index=False, floatfmt=".3f"))
        trained = part[part["kind"] == "trained model"]
        for version in ("0.1", "0.2"):
            mine = trained[trained["policy"].str.startswith(f"{version} ")]
            if mine.empty:
                continue
            by = {m: mine[mine["safety"] == m] for m in MODES if (mine["safety"] == m).any()}
            n = len(next(iter(by.values())))
            md.append(
                f"\nTrained models of envs {version} ({n}): failed episodes "
                + ", ".join(f"{failed(r)} ({m})" for m, r in by.items())
                + "; mean p̃ "
                + ", ".join(f"{r['performance_index'].mean():.4f} ({m})" for m, r in by.items())
                + ".\n"
            )
            md.extend(variant_lines(by))
        on = part[(part["safety"] == "on") & (part["collisions"] + part["off_road"] > 0)]
        for _, r in on.iterrows():
            md.append(f"\n{r['policy']}: failed episodes (seeds) {r.get('failed_seeds', '')}.\n")
        if "ms_per_decision" in part:
            for _, p in part[part["ms_per_decision"].notna()].iterrows():
                md.append(
                    f"\n{p['policy']}: {p['ms_per_decision']:.2f} ms per decision "
                    f"(wall time over decisions, one batch), {p['wall_s']:.0f} s in all.\n"
                )
        if "shield_ms_per_decision" in part:
            ms = part["shield_ms_per_decision"].dropna()
            if len(ms):
                md.append(
                    f"\nWith the shield: {ms.median():.2f} ms per decision per episode, median "
                    f"over the {len(ms)} shielded rows ({ms.min():.2f}–{ms.max():.2f}; wall time "
                    "of the whole evaluation, policy included, over its decisions, one batch of "
                    "all episodes, on a shared machine).\n"
                )
    return "\n".join(md) + "\n"


def failed(rows: pd.DataFrame) -> int:
    """Failed episodes (collisions and off-road ends) summed over the rows."""
    return int((rows["collisions"] + rows["off_road"]).sum())


def present(row: dict[str, Any]) -> dict[str, Any]:
    """A CSV row without its empty (NaN) cells, as :func:`row` would have made it."""
    return {k: v for k, v in row.items() if not (isinstance(v, float) and np.isnan(v))}


def variant_lines(by_mode: dict[str, pd.DataFrame]) -> list[str]:
    """Per variant (the seeds pooled): failed episodes and mean p̃ under each mode."""

    def variant(policy: pd.Series) -> pd.Series:
        # "0.2 agent2-cnn/seed3+shield" -> "agent2-cnn"
        return policy.str.split(" ", n=1).str[1].str.split("/").str[0]

    names = sorted(set().union(*(set(variant(r["policy"])) for r in by_mode.values())))
    lines = []
    for name in names:
        parts = {m: r[variant(r["policy"]) == name] for m, r in by_mode.items()}
        n = max(len(r) for r in parts.values())
        lines.append(
            f"- {name} ({n} models): failed episodes "
            + " / ".join(f"{failed(r)}" for r in parts.values())
            + ", collision-free "
            + " / ".join(
                f"{r['collision_free_%'].min():.1f}–{r['collision_free_%'].max():.1f} %"
                for r in parts.values()
            )
            + ", mean p̃ "
            + " / ".join(f"{r['performance_index'].mean():.3f}" for r in parts.values())
            + f" ({' / '.join(parts)})"
        )
    return [*lines, ""] if lines else []


if __name__ == "__main__":
    main()
