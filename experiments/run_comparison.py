"""Two run roots compared by one key of their runs' ``run.json``: curves and final models.

Usage (from the repository root)::

    python -m experiments.run_comparison --a results/runs --b results/runs_shield --key safety
        --out results/shield_training [--envs overtake] [--seeds 0 1] [--labels A B]
        [--episodes 1000] [--sets eval heldout] [--modes off on] [--no-models]
        [--keep-existing] [--checkpoint-every N [--checkpoint-mode on]
        [--checkpoint-episodes 200]] [--no-figures]

Each root uses the contract layout ``<env>/agent2-cnn/seed<k>/``. A run's arm is the value of
``--key`` in its ``run.json`` (``safety``: ``off``/``rules``/``on``; ``replay``:
``uniform``/``per``; for older runs the same field of ``.hydra/config.yaml``, and without one
the paper's setting: ``safety`` off, ``replay`` uniform). The runs under ``--a`` with the
first value of ``--values`` (default: ``off on`` for ``safety``, ``uniform per`` for
``replay``) are compared with the runs under ``--b`` with the second. A run under a root with
the other value, or whose ``env.sim`` overrides differ from the ``--b`` runs' of its case
(another env version), is skipped with a warning. Under ``--out`` it writes

- ``curves.png``: per case, the collision-free fraction and p̃ of the periodic evaluations
  (the greedy policy, never under a safety layer) against steps, per arm the mean over seeds
  and a min–max band;
- ``comparison.csv``: one row per case, arm and seed: the first evaluation step with 100 %
  collision-free and with p̃ ≥ 1.0, the final and last-five values; the interventions of the
  layer during training when the run recorded them (``safety_interventions`` of
  ``run.json``, docs/runs.md); and the final model (``final_model.zip``) evaluated on each
  episode set of ``--sets`` (``eval``: the 1,000 fixed evaluation episodes, seeds
  1,000,000,000 + i; ``heldout``: seeds 3,000,000,000 + i, docs/safety.md) under each
  ``safety=`` of ``--modes``: collision-free fraction, p̃ and interventions per episode;
- ``comparison.md``: the same as tables, with the command that made it;
- with ``--checkpoint-every N``, ``checkpoints.csv``: each run's ``model_<k>.zip`` with k a
  multiple of N (and its final model) on the first ``--checkpoint-episodes`` evaluation
  episodes under ``safety=`` ``--checkpoint-mode``: the learning curve under the layer, drawn
  dashed in ``curves.png``. Collected runs hold only their final model, so this needs a run
  folder with its checkpoints (the training's own output folder as ``--b``).

The final models run through :func:`experiments.baselines.row` (the harness with the layer
of each mode, as ``results/baselines.md``), with the ``env.sim`` of their run. A missing run
or model is a "pending" row, never an error, so the comparison can be drawn while the runs
train. ``--no-models`` evaluates no model; ``--keep-existing`` keeps the final-model figures
of the existing ``comparison.csv`` (and ``checkpoints.csv``) whose model file (its SHA-256)
and episodes are unchanged.
This module reads results only; the ``truck_lanes`` package never imports it.
:mod:`experiments.per_comparison` is this comparison for ``replay``, with its own file names.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import shlex
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from experiments.loading import RESULTS, first_step, shown
from experiments.run_dirs import EVALUATIONS_CSV, RunInfo, find_run_dirs, read_run_info

AGENT, NET = "agent2", "cnn"
LAST_K = 5
"""Evaluations averaged for the "last five" columns."""
PI_TARGET = 1.0
"""p̃ threshold of the "first step to p̃ ≥ 1.0" column."""
LATE_FROM = 1_000_000
"""[steps] The late-training window of the table: the evaluations from this step on."""
PENDING = "pending"
MODEL_FILE = "final_model.zip"

EVAL_SEED_BASE = 1_000_000_000
"""The harness's fixed evaluation episodes (``truck_lanes.envs.EVAL_SEED_BASE``)."""
HELD_OUT_SEED_BASE = 3_000_000_000
"""The held-out episodes of docs/safety.md, apart from the evaluation and tuning seeds."""
EPISODE_SETS = {"eval": EVAL_SEED_BASE, "heldout": HELD_OUT_SEED_BASE}
"""``--sets``: episode ``i`` of a set has seed ``base + i``."""
SAFETY_MODES = ("off", "rules", "on")
SAFETY_LABELS = {"off": "unshielded", "rules": "rules", "on": "shielded"}
"""The arms' names of a comparison by ``safety``: the layer the runs trained under."""

DEFAULT_VALUES = {"safety": ("off", "on"), "replay": ("uniform", "per")}
"""``--values`` when not given: the paper's setting first."""
KEY_DEFAULTS = {"safety": "off", "replay": "uniform"}
"""The value of a key that a run does not record: the paper's setting."""
LEGACY_VALUES: dict[str, dict[Any, str]] = {"safety": {False: "off", True: "rules"}}
"""Values stored before a key had its modes (``safety`` false/true: no layer, the rules)."""
SAFETY_COUNTS = "safety_interventions"
"""``run.json`` key of the layer's interventions during training (docs/runs.md)."""

CURVE_COLUMNS = (
    "final_step",
    "first_step_collision_free_100",
    "first_step_pi_ge_1",
    "final_collision_free",
    "final_pi",
    "last5_collision_free",
    "last5_pi",
    "n_late_at_100",
    "late_worst_collision_free",
)
TRAIN_COLUMNS = (
    "train_safety",
    "train_from_step",
    "train_decisions",
    "train_episodes",
    "train_interventions",
    "train_interventions_per_episode",
    "train_no_safe",
)
EVAL_METRICS = ("collision_free", "pi", "interventions", "no_safe")
"""Per episode set and mode: the final model's collision-free fraction, p̃, interventions per
episode (all kinds) and decisions without a safe action per episode (the shield's)."""


@dataclass(frozen=True)
class Comparison:
    """What is compared: the key, its two values, and how the outputs name them.

    Attributes:
        key: the ``run.json`` key that tells the arms apart.
        values: the key's value of the ``a`` runs and of the ``b`` runs.
        labels: the arms' names in the tables and figures.
        column: the table's column that holds the label.
        envs: the cases compared.
        seeds: the seeds compared.
        title: the first words of the Markdown text (what is compared).
        figure_title: the figure's title; ``{env}`` stands for the cases.
    """

    key: str
    values: tuple[str, str]
    labels: tuple[str, str]
    column: str
    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    title: str
    figure_title: str
    colors: tuple[str, str] = ("tab:blue", "tab:red")

    def label_of(self, value: str) -> str:
        """The arm name of a key value."""
        return self.labels[self.values.index(value)]


@dataclass(frozen=True)
class Run:
    """One run's evaluations and where they came from."""

    env: str
    arm: str
    seed: int
    path: Path
    evaluations: pd.DataFrame
    sim: Mapping[str, Any]
    record: Mapping[str, Any] = field(default_factory=dict)


def key_value(info: RunInfo, key: str) -> str:
    """The value of ``key`` for a run: its ``run.json``, else ``.hydra/config.yaml``."""
    if key == "replay":
        return info.replay  # read_run_info already looks in both places
    value = info.record.get(key)
    if value is None:
        path = info.path / ".hydra" / "config.yaml"
        config = yaml.safe_load(path.read_text(encoding="utf-8")) if path.is_file() else None
        if isinstance(config, Mapping):
            node = config.get(key)
            value = node.get("name") if isinstance(node, Mapping) else node
    if value is None:
        return KEY_DEFAULTS.get(key, "")
    legacy = LEGACY_VALUES.get(key, {})
    if isinstance(value, bool) and value in legacy:
        return legacy[value]
    return str(value)


def load_runs(roots: Path | Sequence[Path], cmp: Comparison, value: str) -> list[Run]:
    """The Agent2-CNN runs of ``cmp.seeds`` below ``roots`` whose ``cmp.key`` is ``value``."""
    runs: list[Run] = []
    for run_dir in find_run_dirs([roots] if isinstance(roots, Path) else roots):
        try:
            info = read_run_info(run_dir)
        except ValueError as err:
            warnings.warn(f"skipping {run_dir}: {err}", stacklevel=2)
            continue
        if (info.agent, info.net) != (AGENT, NET) or info.seed not in cmp.seeds:
            continue
        if info.env not in cmp.envs or info.experiment == "smoke":
            continue
        found = key_value(info, cmp.key)
        if found != value:
            warnings.warn(
                f"skipping {run_dir}: {cmp.key} {found!r}, expected {value!r}", stacklevel=2
            )
            continue
        frame = pd.read_csv(run_dir / EVALUATIONS_CSV)
        if frame.empty or "timesteps" not in frame.columns:
            continue
        frame = frame.drop_duplicates("timesteps", keep="last").sort_values("timesteps")
        # run.json's env kwargs (synthesized from .hydra/config.yaml for older runs).
        sim = info.env_kwargs.get("sim") or {}
        runs.append(
            Run(
                info.env,
                cmp.label_of(value),
                info.seed,
                run_dir,
                frame.reset_index(drop=True),
                sim,
                info.record,
            )
        )
    return runs


def same_env_version(runs: list[Run], cmp: Comparison) -> list[Run]:
    """Drop runs whose ``env.sim`` overrides differ from the ``b`` runs' of the same case."""
    kept: list[Run] = []
    for env in cmp.envs:
        case = [r for r in runs if r.env == env]
        ref = next((r.sim for r in case if r.arm == cmp.labels[1]), None)
        for r in case:
            if ref is not None and dict(r.sim) != dict(ref):
                warnings.warn(
                    f"skipping {r.path}: env.sim {dict(r.sim)} differs from the "
                    f"{cmp.labels[1]} runs' {dict(ref)} (another env version)",
                    stacklevel=2,
                )
                continue
            kept.append(r)
    return kept


def curve_row(run: Run) -> dict[str, Any]:
    """The learning-curve columns of one run."""
    f = run.evaluations
    last = f.tail(LAST_K)
    late = f.loc[f["timesteps"] >= LATE_FROM, "collision_free"]
    return {
        "final_step": int(f["timesteps"].iloc[-1]),
        "first_step_collision_free_100": first_step(f, "collision_free", 1.0),
        "first_step_pi_ge_1": first_step(f, "performance_index", PI_TARGET),
        "final_collision_free": float(f["collision_free"].iloc[-1]),
        "final_pi": float(f["performance_index"].iloc[-1]),
        "last5_collision_free": float(last["collision_free"].mean()),
        "last5_pi": float(last["performance_index"].mean()),
        "n_late_at_100": int((late >= 1.0 - 1e-12).sum()) if len(late) else math.nan,
        "late_worst_collision_free": float(late.min()) if len(late) else math.nan,
    }


def training_interventions(run: Run) -> dict[str, Any]:
    """The layer trained under, and its interventions from ``run.json`` (NaN: not recorded)."""
    legacy = LEGACY_VALUES["safety"]
    safety = run.record.get("safety", "off")
    safety = legacy.get(safety, str(safety)) if isinstance(safety, bool) else str(safety)
    counts = run.record.get(SAFETY_COUNTS)
    if not isinstance(counts, Mapping) or not counts.get("decisions"):
        return {"train_safety": safety, **{c: math.nan for c in TRAIN_COLUMNS[1:]}}
    meta = ("from_step", "decisions", "episodes")
    total = sum(int(v) for k, v in counts.items() if k not in meta)
    episodes = int(counts.get("episodes", 0))
    return {
        "train_safety": safety,
        "train_from_step": int(counts.get("from_step", 0)),
        "train_decisions": int(counts["decisions"]),
        "train_episodes": episodes,
        "train_interventions": total,
        "train_interventions_per_episode": total / episodes if episodes else math.nan,
        "train_no_safe": int(counts["no_safe"]) if "no_safe" in counts else math.nan,
    }


def eval_columns(sets: Sequence[str], modes: Sequence[str]) -> list[str]:
    """The final-model columns: ``<set>_<mode>_<metric>``."""
    return [f"{s}_{m}_{metric}" for s in sets for m in modes for metric in EVAL_METRICS]


def comparison_table(runs: list[Run], cmp: Comparison) -> pd.DataFrame:
    """One row per case, arm and seed; a run not found has ``final_step`` NaN."""
    found = {(r.env, r.arm, r.seed): r for r in runs}
    rows = []
    for env in cmp.envs:
        for label in cmp.labels:
            for seed in cmp.seeds:
                row: dict[str, Any] = {"env": env, cmp.column: label, "seed": seed}
                run = found.get((env, label, seed))
                if run is not None:
                    row.update(curve_row(run))
                    row.update(training_interventions(run))
                    row["run_dir"] = str(shown(run.path))
                rows.append(row)
    columns = ["env", cmp.column, "seed", *CURVE_COLUMNS]
    return pd.DataFrame(rows).reindex(columns=[*columns, *TRAIN_COLUMNS, "run_dir"])


# --------------------------------------------------------------------------- final models


Evaluator = Callable[[Path, str, Mapping[str, Any], str, int, int], dict[str, float]]
"""``(model, env, sim, mode, seed_base, episodes) -> {metric: value}`` of :data:`EVAL_METRICS`."""


def evaluate_model(
    model: Path, env: str, sim: Mapping[str, Any], mode: str, seed_base: int, episodes: int
) -> dict[str, float]:
    """One final model on ``episodes`` episodes from ``seed_base`` under ``safety=mode``.

    Through :func:`experiments.baselines.row`, the harness that ``results/baselines.md`` uses.
    """
    # Imported here: the curves need no simulator (nor its compile time).
    from experiments.baselines import layered, row
    from truck_lanes.agents import load_policy

    policy = load_policy(model)
    policy.name = str(shown(model.parent))
    r = row(layered(policy, mode), env, episodes, dict(sim) or None, "trained model", seed_base)
    kinds = {k: v for k, v in r.items() if k.startswith("interventions/") and v == v}
    return {
        "collision_free": r["collision_free_%"] / 100,
        "pi": float(r["performance_index"]),
        "interventions": float(sum(kinds.values())) if kinds else 0.0,
        "no_safe": float(r.get("interventions/no_safe", math.nan)),
    }


def sha256(path: Path) -> str:
    """The file's SHA-256, hex."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def add_final_models(
    table: pd.DataFrame,
    cmp: Comparison,
    sets: Sequence[str],
    modes: Sequence[str],
    episodes: int,
    evaluate: Evaluator | None = evaluate_model,
    kept: pd.DataFrame | None = None,
    runs: Sequence[Run] = (),
) -> pd.DataFrame:
    """``table`` with each run's final model evaluated on ``sets`` under ``modes``.

    ``evaluate=None`` evaluates nothing (the columns stay empty). A row of ``kept`` (an earlier
    ``comparison.csv``) with the same model SHA-256 and episodes gives its figures instead of an
    evaluation.
    """
    table = table.copy()
    columns = eval_columns(sets, modes)
    for c in ("model", "model_sha256", "episodes", *columns):
        table[c] = math.nan
    table["model"] = table["model"].astype(object)
    table["model_sha256"] = table["model_sha256"].astype(object)
    by_key = {(r.env, r.arm, r.seed): r for r in runs}
    old: dict[tuple[str, str, int], Mapping[str, Any]] = {}
    if kept is not None and not kept.empty and cmp.column in kept:
        for rec in kept.to_dict("records"):
            old[(str(rec["env"]), str(rec[cmp.column]), int(rec["seed"]))] = rec
    for i, r in table.iterrows():
        run = by_key.get((str(r["env"]), str(r[cmp.column]), int(r["seed"])))
        if run is None or not (run.path / MODEL_FILE).is_file():
            continue
        model = run.path / MODEL_FILE
        digest = sha256(model)
        table.at[i, "model"] = str(shown(model))
        table.at[i, "model_sha256"] = digest
        table.at[i, "episodes"] = episodes
        before = old.get((run.env, run.arm, run.seed), {})
        same = before.get("model_sha256") == digest and before.get("episodes") == episodes
        for s in sets:
            for m in modes:
                names = [f"{s}_{m}_{metric}" for metric in EVAL_METRICS]
                if same and pd.notna(before.get(names[0], math.nan)):
                    for n in names:
                        table.at[i, n] = before.get(n, math.nan)
                    continue
                if evaluate is None:
                    continue
                got = evaluate(model, run.env, run.sim, m, EPISODE_SETS[s], episodes)
                for metric, n in zip(EVAL_METRICS, names, strict=True):
                    table.at[i, n] = got.get(metric, math.nan)
    return table


CHECKPOINT_COLUMNS = (
    "env",
    "arm",
    "seed",
    "timesteps",
    "mode",
    "episodes",
    "model",
    "model_sha256",
    "collision_free",
    "pi",
    "interventions",
    "no_safe",
)


def checkpoint_models(run: Run, every: int) -> list[tuple[int, Path]]:
    """The run's ``model_<N>.zip`` with N a multiple of ``every``, and its final model."""
    found: dict[int, Path] = {}
    for path in run.path.glob("model_*.zip"):
        step = path.stem.removeprefix("model_")
        if step.isdigit() and int(step) % every == 0:
            found[int(step)] = path
    final = run.path / MODEL_FILE
    if final.is_file():
        found.setdefault(int(run.evaluations["timesteps"].iloc[-1]), final)
    return sorted(found.items())


def checkpoint_curves(
    runs: Sequence[Run],
    every: int,
    mode: str,
    episodes: int,
    evaluate: Evaluator,
    kept: pd.DataFrame | None = None,
) -> pd.DataFrame:
    """Each run's checkpoints every ``every`` steps on the first ``episodes`` evaluation
    episodes under ``safety=mode``: the learning curve under a layer, which the periodic
    evaluations (always without one) do not give. Rows of ``kept`` with the same model
    SHA-256, mode and episodes are taken instead of evaluating again."""
    old: dict[tuple[str, str, int], Mapping[str, Any]] = {}
    if kept is not None:
        for rec in kept.to_dict("records"):
            old[(str(rec["model_sha256"]), str(rec["mode"]), int(rec["episodes"]))] = rec
    rows = []
    for run in runs:
        for step, model in checkpoint_models(run, every):
            digest = sha256(model)
            row: dict[str, Any] = {
                "env": run.env,
                "arm": run.arm,
                "seed": run.seed,
                "timesteps": step,
                "mode": mode,
                "episodes": episodes,
                "model": str(shown(model)),
                "model_sha256": digest,
            }
            before = old.get((digest, mode, episodes))
            if before is not None:
                row.update({m: before[m] for m in EVAL_METRICS})
            else:
                row.update(evaluate(model, run.env, run.sim, mode, EVAL_SEED_BASE, episodes))
            rows.append(row)
    return pd.DataFrame(rows, columns=list(CHECKPOINT_COLUMNS))


def checkpoints_markdown(frame: pd.DataFrame, cmp: Comparison) -> str:
    """The checkpoint evaluations as one table."""
    if frame.empty:
        return "No checkpoints (`model_<N>.zip`) in the run folders: nothing evaluated."
    out = [
        f"| {cmp.column} | seed | step | safety | episodes | coll.-free | p̃ "
        "| interventions / ep. |",
        "|---" * 8 + "|",
    ]
    for _, r in frame.sort_values(["env", "arm", "seed", "timesteps"]).iterrows():
        out.append(
            f"| {r['arm']} | {int(r['seed'])} | {int(r['timesteps']) / 1000:,.0f}k | "
            f"{r['mode']} | {int(r['episodes']):,} | {100 * r['collision_free']:.1f} % | "
            f"{r['pi']:.3f} | {r['interventions']:.2f} |"
        )
    return "\n".join(out)


# --------------------------------------------------------------------------- Markdown


def _fmt(column: str, value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "never" if column.startswith("first_step") else "–"
    if column.startswith("first_step") or column == "final_step":
        return f"{value / 1000:,.0f}k"
    if column.startswith("n_"):
        return f"{value:.0f}"
    if "collision_free" in column:
        return f"{100 * value:.1f} %"
    return f"{value:.3f}"


def _fmt_mean_sd(column: str, mean: float, sd: float) -> str:
    if math.isnan(sd):
        return _fmt(column, mean)
    if column.startswith("first_step"):
        return f"{mean / 1000:,.0f}k ± {sd / 1000:,.0f}k"
    if column.startswith("n_"):
        return f"{mean:.1f} ± {sd:.1f}"
    if "collision_free" in column:
        return f"{100 * mean:.1f} ± {100 * sd:.1f} %"
    return f"{mean:.3f} ± {sd:.3f}"


_HEADERS = {
    "seed": "seed",
    "final_step": "steps",
    "first_step_collision_free_100": "first 100 % coll.-free",
    "first_step_pi_ge_1": "first p̃ ≥ 1.0",
    "final_collision_free": "final coll.-free",
    "final_pi": "final p̃",
    "last5_collision_free": "last-5 coll.-free",
    "last5_pi": "last-5 p̃",
    "n_late_at_100": f"evals at 100 % from {LATE_FROM / 1e6:.0f}M",
    "late_worst_collision_free": f"worst coll.-free from {LATE_FROM / 1e6:.0f}M",
}


def _summary_cells(done: pd.DataFrame, metrics: Sequence[str]) -> list[str]:
    """Mean ± std over the seeds present, per metric."""
    cells = []
    for c in metrics:
        vals = done[c].dropna()
        if not len(vals):
            cells.append(PENDING if done.empty else _fmt(c, math.nan))
            continue
        sd = float(vals.std(ddof=1)) if len(vals) > 1 else math.nan
        text = _fmt_mean_sd(c, float(vals.mean()), sd)
        if len(vals) < len(done):
            text += f" ({len(vals)} of {len(done)})"
        cells.append(text)
    return cells


def curves_markdown(table: pd.DataFrame, cmp: Comparison) -> str:
    """The learning-curve table, one section per case; missing runs read "pending"."""
    metrics = list(_HEADERS)[2:]
    out = [
        f"{cmp.title}, seeds "
        f'{", ".join(map(str, sorted(table["seed"].unique())))}. "never": the threshold was '
        'not reached by the last evaluation; "pending": the run is not there yet. Mean ± '
        "std over the seeds present (a first step that was never reached leaves the mean).",
        "",
    ]
    for env in cmp.envs:
        out += [f"### {env}", ""]
        out.append(f"| {cmp.column} | " + " | ".join(_HEADERS.values()) + " |")
        out.append("|---" * (len(_HEADERS) + 1) + "|")
        for label in cmp.labels:
            rows = table[(table["env"] == env) & (table[cmp.column] == label)]
            for _, r in rows.iterrows():
                if pd.isna(r["final_step"]):
                    cells = [PENDING] * (len(_HEADERS) - 1)
                else:
                    cells = [_fmt(c, r[c]) for c in list(_HEADERS)[1:]]
                out.append(f"| {label} | {int(r['seed'])} | " + " | ".join(cells) + " |")
            done = rows.dropna(subset=["final_step"])
            summary = [f"n = {len(done)}", "", *_summary_cells(done, metrics)]
            out.append(f"| **{label}** mean | " + " | ".join(summary) + " |")
        out.append("")
    return "\n".join(out)


def training_markdown(table: pd.DataFrame, cmp: Comparison) -> str:
    """One line per run on the layer's interventions during training."""
    out = [
        "Interventions of the safety layer during training (the executed actions of the "
        f"training env, `{SAFETY_COUNTS}` of `run.json`):",
        "",
    ]
    for _, r in table.iterrows():
        name = f"{r['env']}, {r[cmp.column]}, seed {int(r['seed'])}"
        if pd.isna(r["final_step"]):
            out.append(f"- {name}: {PENDING}")
        elif r["train_safety"] == "off":
            out.append(f"- {name}: trained without a layer")
        elif pd.isna(r["train_decisions"]):
            out.append(f"- {name}: not recorded (the run was made before training counted them)")
        else:
            since = int(r["train_from_step"])
            where = f" (counted from step {since:,})" if since else ""
            no_safe = r["train_no_safe"]
            extra = f", {int(no_safe):,} without a safe action" if no_safe == no_safe else ""
            out.append(
                f"- {name}: {int(r['train_interventions']):,} interventions in "
                f"{int(r['train_decisions']):,} decisions{where}"
                f" ({100 * r['train_interventions'] / r['train_decisions']:.2f} %; "
                f"{r['train_interventions_per_episode']:.2f} per episode over "
                f"{int(r['train_episodes']):,} episodes{extra})"
            )
    return "\n".join(out)


def models_markdown(
    table: pd.DataFrame, cmp: Comparison, sets: Sequence[str], modes: Sequence[str]
) -> str:
    """Per case and episode set, the final models under each mode."""
    if not sets or not modes:
        return ""
    headers: list[tuple[str, str]] = []
    for m in modes:
        headers += [(f"{m}_collision_free", f"{m}: coll.-free"), (f"{m}_pi", f"{m}: p̃")]
        if m != "off":
            headers += [
                (f"{m}_interventions", f"{m}: interventions / ep."),
                (f"{m}_no_safe", f"{m}: no safe action / ep."),
            ]
    out = []
    for env in cmp.envs:
        for s in sets:
            out += [
                f"### {env}, final models, {s} episodes (seeds {EPISODE_SETS[s]:,} + i)",
                "",
                f"| {cmp.column} | seed | " + " | ".join(h for _, h in headers) + " |",
                "|---" * (len(headers) + 2) + "|",
            ]
            for label in cmp.labels:
                rows = table[(table["env"] == env) & (table[cmp.column] == label)]
                for _, r in rows.iterrows():
                    cells = []
                    for c, _ in headers:
                        v = r[f"{s}_{c}"]
                        if v == v:
                            cells.append(f"{v:.3f}" if "collision" not in c else f"{100 * v:.1f} %")
                        elif pd.isna(r["model"]):
                            cells.append(PENDING)
                        else:
                            cells.append("–")
                    out.append(f"| {label} | {int(r['seed'])} | " + " | ".join(cells) + " |")
                done = rows.dropna(subset=[f"{s}_{headers[0][0]}"])
                if len(done) > 1:
                    cells = []
                    for c, _ in headers:
                        vals = done[f"{s}_{c}"].dropna()
                        mean = float(vals.mean()) if len(vals) else math.nan
                        cells.append(
                            "–"
                            if mean != mean
                            else f"{100 * mean:.1f} %"
                            if "collision" in c
                            else f"{mean:.3f}"
                        )
                    out.append(
                        f"| **{label}** mean | n = {len(done)} | " + " | ".join(cells) + " |"
                    )
            out.append("")
    return "\n".join(out)


# --------------------------------------------------------------------------- figure


def plot_curves(
    runs: list[Run],
    cmp: Comparison,
    envs: Sequence[str],
    path: Path,
    checkpoints: pd.DataFrame | None = None,
) -> Path:
    """Collision-free fraction and p̃ against steps, one row of panels per case.

    ``checkpoints`` (:func:`checkpoint_curves`) adds dashed lines: the checkpoints under
    their layer, the mean over seeds.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, grid = plt.subplots(
        len(envs), 2, figsize=(11, 4 * len(envs)), constrained_layout=True, squeeze=False
    )
    colors = dict(zip(cmp.labels, cmp.colors, strict=True))
    for env, axes in zip(envs, grid, strict=True):
        for ax, column, label in (
            (axes[0], "collision_free", "collision-free episodes"),
            (axes[1], "performance_index", "p̃"),
        ):
            for arm in cmp.labels:
                case = [r for r in runs if r.env == env and r.arm == arm]
                if not case:
                    ax.plot([], [], color=colors[arm], label=f"{arm}: {PENDING}")
                    continue
                wide = pd.concat(
                    [r.evaluations.set_index("timesteps")[column].rename(r.seed) for r in case],
                    axis=1,
                ).sort_index()
                steps = wide.index.to_numpy() / 1e6
                ax.plot(
                    steps,
                    wide.mean(axis=1).to_numpy(),
                    color=colors[arm],
                    label=(
                        f"{arm} (mean of {len(case)} seeds, band min–max)"
                        if len(case) > 1
                        else f"{arm} (1 seed)"
                    ),
                )
                ax.fill_between(
                    steps,
                    wide.min(axis=1).to_numpy(),
                    wide.max(axis=1).to_numpy(),
                    color=colors[arm],
                    alpha=0.2,
                    linewidth=0,
                )
            if checkpoints is not None and not checkpoints.empty:
                metric = "collision_free" if column == "collision_free" else "pi"
                for arm in cmp.labels:
                    mine = checkpoints[(checkpoints["env"] == env) & (checkpoints["arm"] == arm)]
                    if mine.empty:
                        continue
                    mean = mine.groupby("timesteps")[metric].mean()
                    ax.plot(
                        mean.index.to_numpy() / 1e6,
                        mean.to_numpy(),
                        color=colors[arm],
                        linestyle="--",
                        marker="o",
                        markersize=3,
                        label=f"{arm}, checkpoints with safety={mine['mode'].iloc[0]} "
                        f"({int(mine['episodes'].iloc[0])} ep., mean of "
                        f"{mine['seed'].nunique()})",
                    )
            ax.set_xlabel("training steps [M]")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="lower right")
        axes[1].axhline(PI_TARGET, color="grey", linewidth=0.8, linestyle=":")
    fig.suptitle(cmp.figure_title.format(env=", ".join(envs)))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- command


def load_both(a: Path | Sequence[Path], b: Path | Sequence[Path], cmp: Comparison) -> list[Run]:
    """The runs of both arms, of one env version."""
    return same_env_version(
        [*load_runs(a, cmp, cmp.values[0]), *load_runs(b, cmp, cmp.values[1])], cmp
    )


def compare(
    a: Path | Sequence[Path],
    b: Path | Sequence[Path],
    cmp: Comparison,
    out: Path,
    *,
    sets: Sequence[str] = tuple(EPISODE_SETS),
    modes: Sequence[str] = ("off", "on"),
    episodes: int = 1000,
    evaluate: Evaluator | None = evaluate_model,
    keep_existing: bool = False,
    figures: bool = True,
    command: str = "",
    checkpoint_every: int = 0,
    checkpoint_mode: str = "on",
    checkpoint_episodes: int = 200,
) -> pd.DataFrame:
    """Write ``comparison.csv``, ``comparison.md`` and ``curves.png`` under ``out``.

    With ``checkpoint_every`` > 0 also ``checkpoints.csv``: :func:`checkpoint_curves`.
    """
    runs = load_both(a, b, cmp)
    csv = out / "comparison.csv"
    kept = pd.read_csv(csv) if keep_existing and csv.is_file() else None
    t0 = time.perf_counter()
    table = add_final_models(
        comparison_table(runs, cmp), cmp, sets, modes, episodes, evaluate, kept, runs
    )
    ckpt: pd.DataFrame | None = None
    if checkpoint_every > 0 and evaluate is not None:
        ckpt_csv = out / "checkpoints.csv"
        ckpt_kept = pd.read_csv(ckpt_csv) if keep_existing and ckpt_csv.is_file() else None
        ckpt = checkpoint_curves(
            runs, checkpoint_every, checkpoint_mode, checkpoint_episodes, evaluate, ckpt_kept
        )
    wall = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(csv, index=False)
    if ckpt is not None:
        ckpt.to_csv(out / "checkpoints.csv", index=False)
    n_models = int(table["model"].notna().sum())
    made = f"Made by `{command}`" if command else "Made by `experiments/run_comparison.py`"
    if evaluate is not None:
        made += f" ({wall:.0f} s for the models evaluated"
        made += ", the others kept from the last comparison.csv)" if kept is not None else ")"
    text = [
        f"# {cmp.title}",
        "",
        made + ".",
        "",
        "## Learning curves",
        "",
        "The periodic evaluations of each run (`evaluations.csv`: the greedy policy on the "
        "1,000 fixed evaluation episodes, without any safety layer) "
        "[curves.png](curves.png).",
        "",
        curves_markdown(table, cmp),
        training_markdown(table, cmp),
        "",
        *(
            []
            if ckpt is None
            else [
                f"Checkpoints every {checkpoint_every:,} steps (and the final model) on the "
                f"first {checkpoint_episodes:,} evaluation episodes with "
                f"`safety={checkpoint_mode}` (`checkpoints.csv`, the dashed lines of the "
                "figure):",
                "",
                checkpoints_markdown(ckpt, cmp),
                "",
            ]
        ),
        "## Final models",
        "",
        f"Each run's `{MODEL_FILE}` ({n_models} found) on {episodes:,} episodes per set, "
        f"with `safety=` {', '.join(modes)} (the harness of `experiments/baselines.py`). "
        '"pending": the run or its model is not there yet; "–": not evaluated.',
        "",
        models_markdown(table, cmp, sets, modes),
    ]
    (out / "comparison.md").write_text("\n".join(text) + "\n", encoding="utf-8")
    if figures:
        plot_curves(runs, cmp, cmp.envs, out / "curves.png", ckpt)
    return table


def comparison_for(
    key: str,
    values: Sequence[str] | None,
    labels: Sequence[str] | None,
    envs: Sequence[str],
    seeds: Sequence[int],
) -> Comparison:
    """The :class:`Comparison` of the command line's choices.

    Raises:
        SystemExit: naming the option, for a key without default values or a wrong count.
    """
    if values is None:
        if key not in DEFAULT_VALUES:
            raise SystemExit(f"--values: needed for --key {key!r} (two values: a's, then b's)")
        values = DEFAULT_VALUES[key]
    if len(values) != 2:
        raise SystemExit(f"--values: two values (a's, then b's), got {list(values)}")
    if key == "safety":
        bad = [v for v in values if v not in SAFETY_MODES]
        if bad:
            raise SystemExit(f"--values: {bad} not allowed for safety: choose from off, rules, on")
        default_labels = tuple(SAFETY_LABELS[v] for v in values)
        title = "Agent2-CNN trained without and with the safety layer"
        column = "training"
    else:
        default_labels = tuple(values)
        title = f"Agent2-CNN, {key} {values[0]} against {values[1]}"
        column = key
    labels = tuple(labels) if labels is not None else default_labels
    if len(labels) != 2 or labels[0] == labels[1]:
        raise SystemExit(f"--labels: two different names, got {list(labels)}")
    return Comparison(
        key=key,
        values=(str(values[0]), str(values[1])),
        labels=(str(labels[0]), str(labels[1])),
        column=column,
        envs=tuple(envs),
        seeds=tuple(seeds),
        title=title,
        figure_title=f"{title} ({{env}}): the periodic evaluations, without a layer",
    )


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--a", type=Path, default=RESULTS / "runs", help="root of the first arm")
    p.add_argument("--b", type=Path, required=True, help="root of the second arm")
    p.add_argument("--key", required=True, help="run.json key: safety, replay, ...")
    p.add_argument("--values", nargs=2, default=None, help="the key's value in a, then in b")
    p.add_argument("--labels", nargs=2, default=None, help="the arms' names in the outputs")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--envs", nargs="+", default=["overtake"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--sets", nargs="+", default=list(EPISODE_SETS), choices=list(EPISODE_SETS))
    p.add_argument("--modes", nargs="+", default=["off", "on"], choices=list(SAFETY_MODES))
    p.add_argument("--no-models", action="store_true", help="evaluate no final model")
    p.add_argument(
        "--keep-existing",
        action="store_true",
        help="keep the final-model figures of <out>/comparison.csv for unchanged models",
    )
    p.add_argument(
        "--checkpoint-every",
        type=int,
        default=0,
        help="also evaluate the runs' model_<N>.zip with N a multiple of this (0: none)",
    )
    p.add_argument("--checkpoint-mode", default="on", choices=list(SAFETY_MODES))
    p.add_argument("--checkpoint-episodes", type=int, default=200)
    p.add_argument("--no-figures", action="store_true")
    args = p.parse_args(argv)
    if args.checkpoint_every < 0 or args.checkpoint_episodes < 1:
        raise SystemExit(
            "--checkpoint-every >= 0 and --checkpoint-episodes >= 1 are allowed, got "
            f"{args.checkpoint_every} and {args.checkpoint_episodes}"
        )
    if args.episodes < 1:
        raise SystemExit(f"--episodes: {args.episodes} is not allowed: choose a count >= 1")
    cmp = comparison_for(args.key, args.values, args.labels, args.envs, args.seeds)
    words = [
        "python",
        "-m",
        "experiments.run_comparison",
        *(sys.argv[1:] if argv is None else argv),
    ]
    table = compare(
        args.a,
        args.b,
        cmp,
        args.out,
        sets=args.sets,
        modes=args.modes,
        episodes=args.episodes,
        evaluate=None if args.no_models else evaluate_model,
        keep_existing=args.keep_existing,
        figures=not args.no_figures,
        command=" ".join(shlex.quote(w) for w in words),
        checkpoint_every=args.checkpoint_every,
        checkpoint_mode=args.checkpoint_mode,
        checkpoint_episodes=args.checkpoint_episodes,
    )
    n = int(table["final_step"].notna().sum())
    m = int(table["model"].notna().sum())
    print(
        f"{n} of {len(table)} runs found, {m} final models; wrote {args.out}/comparison.md",
        file=sys.stderr,
    )
    print((args.out / "comparison.md").read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
