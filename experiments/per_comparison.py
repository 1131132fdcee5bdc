"""Prioritized against uniform replay for Agent2-CNN on both cases.

Usage (from the repository root)::

    python -m experiments.per_comparison [--uniform results/runs] [--per results/runs_per]
        [--out results/per] [--seeds 0 1 2]

The PER runs come from the ``per`` experiment (``conf/experiment/per.yaml``)::

    python -m truck_lanes.run -m experiment=per hydra/launcher=local
    python experiments/collect_run.py multirun_per results/runs_per

and the uniform runs of the same seeds from the main grid (``results/runs``). Both roots use
the contract layout ``<env>/agent2-cnn/seed<k>/``; each run's ``run.json`` (or, for older
runs, ``.hydra/config.yaml``) says which replay it used (no ``replay`` node: uniform, the
paper's). A run under a root with the other replay, or whose ``env.sim`` overrides differ
from the other root's runs of that case (another env version), is skipped with a warning.
Under ``--out`` the script writes

- ``per_<env>.png``: collision-free fraction and p̃ against steps, PER and uniform, the mean
  over seeds and a min–max band;
- ``per_table.md`` / ``per_table.csv``: per case, replay and seed, the first evaluation step
  with 100 % collision-free episodes and with p̃ ≥ 1.0, the final values and the mean of the
  last five evaluations, with a mean ± std row per replay.

A missing run is a "pending" row, never an error, so the comparison can be drawn while the
runs train. This module reads results only; the ``truck_lanes`` package never imports it.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from experiments.loading import DEFAULT_ROOTS, PER_ROOT, RESULTS, first_step
from experiments.run_dirs import EVALUATIONS_CSV, find_run_dirs, read_run_info

ENVS = ("highway", "overtake")
AGENT, NET = "agent2", "cnn"
SEEDS = (0, 1, 2)
REPLAYS = ("uniform", "per")
LAST_K = 5
"""Evaluations averaged for the "last five" columns."""
PI_TARGET = 1.0
"""p̃ threshold of the "first step to p̃ ≥ 1.0" column."""
LATE_FROM = 1_000_000
"""[steps] The late-training window of the table: the evaluations from this step on."""
PENDING = "pending"

COLUMNS = (
    "env",
    "replay",
    "seed",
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


@dataclass(frozen=True)
class Run:
    """One run's evaluations and where they came from."""

    env: str
    replay: str
    seed: int
    path: Path
    evaluations: pd.DataFrame
    sim: Mapping[str, Any]


def load_runs(roots: Path | Sequence[Path], replay: str, seeds: Sequence[int] = SEEDS) -> list[Run]:
    """The Agent2-CNN runs of ``seeds`` below ``roots`` that used ``replay``."""
    runs: list[Run] = []
    for run_dir in find_run_dirs([roots] if isinstance(roots, Path) else roots):
        try:
            info = read_run_info(run_dir)
        except ValueError as err:
            warnings.warn(f"skipping {run_dir}: {err}", stacklevel=2)
            continue
        if (info.agent, info.net) != (AGENT, NET) or info.seed not in seeds:
            continue
        if info.experiment == "smoke":
            continue
        if info.replay != replay:
            warnings.warn(
                f"skipping {run_dir}: replay {info.replay!r}, expected {replay!r}",
                stacklevel=2,
            )
            continue
        frame = pd.read_csv(run_dir / EVALUATIONS_CSV)
        if frame.empty or "timesteps" not in frame.columns:
            continue
        frame = frame.drop_duplicates("timesteps", keep="last").sort_values("timesteps")
        # run.json's env kwargs (synthesized from .hydra/config.yaml for older runs).
        sim = info.env_kwargs.get("sim") or {}
        runs.append(Run(info.env, replay, info.seed, run_dir, frame.reset_index(drop=True), sim))
    return runs


def same_env_version(runs: list[Run]) -> list[Run]:
    """Drop runs whose ``env.sim`` overrides differ from the PER runs' of the same case."""
    kept: list[Run] = []
    for env in ENVS:
        case = [r for r in runs if r.env == env]
        ref = next((r.sim for r in case if r.replay == "per"), None)
        for r in case:
            if ref is not None and dict(r.sim) != dict(ref):
                warnings.warn(
                    f"skipping {r.path}: env.sim {dict(r.sim)} differs from the PER runs' "
                    f"{dict(ref)} (another env version)",
                    stacklevel=2,
                )
                continue
            kept.append(r)
    return kept


def run_row(run: Run) -> dict[str, Any]:
    """The table row of one run."""
    f = run.evaluations
    last = f.tail(LAST_K)
    late = f.loc[f["timesteps"] >= LATE_FROM, "collision_free"]
    return {
        "env": run.env,
        "replay": run.replay,
        "seed": run.seed,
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


def comparison_table(runs: list[Run], seeds: Sequence[int] = SEEDS) -> pd.DataFrame:
    """One row per case, replay and seed; a run not found is a row with ``final_step`` NaN."""
    found = {(r.env, r.replay, r.seed): r for r in runs}
    rows = []
    for env in ENVS:
        for replay in REPLAYS:
            for seed in seeds:
                run = found.get((env, replay, seed))
                rows.append(run_row(run) if run else {"env": env, "replay": replay, "seed": seed})
    return pd.DataFrame(rows, columns=list(COLUMNS))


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


def table_markdown(table: pd.DataFrame) -> str:
    """The table as Markdown, one section per case; missing runs read "pending"."""
    metrics = list(_HEADERS)[2:]
    out = [
        "Agent2-CNN, uniform (the paper's) against prioritized replay (PER), seeds "
        f'{", ".join(map(str, sorted(table["seed"].unique())))}. "never": the threshold was '
        'not reached by the last evaluation; "pending": the run is not there yet. Mean ± '
        "std over the seeds present (a first step that was never reached leaves the mean).",
        "",
    ]
    for env in ENVS:
        out += [f"### {env}", ""]
        out.append("| replay | " + " | ".join(_HEADERS.values()) + " |")
        out.append("|---" * (len(_HEADERS) + 1) + "|")
        for replay in REPLAYS:
            rows = table[(table["env"] == env) & (table["replay"] == replay)]
            for _, r in rows.iterrows():
                if pd.isna(r["final_step"]):
                    cells = [PENDING] * (len(_HEADERS) - 1)
                else:
                    cells = [_fmt(c, r[c]) for c in list(_HEADERS)[1:]]
                out.append(f"| {replay} | {int(r['seed'])} | " + " | ".join(cells) + " |")
            done = rows.dropna(subset=["final_step"])
            summary = [f"n = {len(done)}", ""]
            for c in metrics:
                vals = done[c].dropna()
                if not len(vals):
                    summary.append(PENDING if done.empty else _fmt(c, math.nan))
                    continue
                sd = float(vals.std(ddof=1)) if len(vals) > 1 else math.nan
                text = _fmt_mean_sd(c, float(vals.mean()), sd)
                if len(vals) < len(done):
                    text += f" ({len(vals)} of {len(done)})"
                summary.append(text)
            out.append(f"| **{replay}** mean | " + " | ".join(summary) + " |")
        out.append("")
    return "\n".join(out)


def plot_case(runs: list[Run], env: str, path: Path) -> Path:
    """Collision-free fraction and p̃ against steps for one case, PER and uniform."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    colors = {"uniform": "tab:blue", "per": "tab:red"}
    for ax, column, label in (
        (axes[0], "collision_free", "collision-free episodes"),
        (axes[1], "performance_index", "p̃"),
    ):
        for replay in REPLAYS:
            case = [r for r in runs if r.env == env and r.replay == replay]
            if not case:
                ax.plot([], [], color=colors[replay], label=f"{replay}: {PENDING}")
                continue
            wide = pd.concat(
                [r.evaluations.set_index("timesteps")[column].rename(r.seed) for r in case],
                axis=1,
            ).sort_index()
            steps = wide.index.to_numpy() / 1e6
            ax.plot(
                steps,
                wide.mean(axis=1).to_numpy(),
                color=colors[replay],
                label=(
                    f"{replay} (mean of {len(case)} seeds, band min–max)"
                    if len(case) > 1
                    else f"{replay} (1 seed)"
                ),
            )
            ax.fill_between(
                steps,
                wide.min(axis=1).to_numpy(),
                wide.max(axis=1).to_numpy(),
                color=colors[replay],
                alpha=0.2,
                linewidth=0,
            )
        ax.set_xlabel("training steps [M]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    axes[1].axhline(PI_TARGET, color="grey", linewidth=0.8, linestyle=":")
    fig.suptitle(f"Agent2-CNN, {env}: prioritized vs uniform replay")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def compare(
    uniform_root: Path | Sequence[Path],
    per_root: Path,
    out: Path,
    seeds: Sequence[int] = SEEDS,
    figures: bool = True,
) -> pd.DataFrame:
    """Write the table (and figures) under ``out``; return the table."""
    runs = same_env_version(
        [*load_runs(uniform_root, "uniform", seeds), *load_runs(per_root, "per", seeds)]
    )
    table = comparison_table(runs, seeds)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "per_table.csv", index=False)
    (out / "per_table.md").write_text(table_markdown(table) + "\n", encoding="utf-8")
    if figures:
        for env in ENVS:
            plot_case(runs, env, out / f"per_{env}.png")
    return table


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--uniform", type=Path, default=DEFAULT_ROOTS[0])
    p.add_argument("--per", type=Path, default=PER_ROOT)
    p.add_argument("--out", type=Path, default=RESULTS / "per")
    p.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    p.add_argument("--no-figures", action="store_true")
    a = p.parse_args(argv)
    table = compare(a.uniform, a.per, a.out, a.seeds, figures=not a.no_figures)
    n = int(table["final_step"].notna().sum())
    print(f"{n} of {len(table)} runs found; wrote {a.out}/per_table.md", file=sys.stderr)
    print(table_markdown(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
