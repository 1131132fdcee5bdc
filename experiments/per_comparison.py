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
runs train. It is :mod:`experiments.run_comparison`'s comparison by ``replay`` (without the
final-model evaluations), under its own file names. This module reads results only; the
``truck_lanes`` package never imports it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from experiments import run_comparison as rc
from experiments.loading import DEFAULT_ROOTS, PER_ROOT, RESULTS
from experiments.run_comparison import LAST_K, LATE_FROM, PENDING, PI_TARGET, Run

__all__ = [
    "COLUMNS",
    "ENVS",
    "LAST_K",
    "LATE_FROM",
    "PENDING",
    "PI_TARGET",
    "REPLAYS",
    "SEEDS",
    "Run",
    "compare",
    "comparison_table",
    "load_runs",
    "plot_case",
    "run_row",
    "same_env_version",
    "table_markdown",
]

ENVS = ("highway", "overtake")
SEEDS = (0, 1, 2)
REPLAYS = ("uniform", "per")
COLUMNS = ("env", "replay", "seed", *rc.CURVE_COLUMNS)


def comparison(seeds: Sequence[int] = SEEDS) -> rc.Comparison:
    """Uniform (the paper's) against prioritized replay, by ``replay`` of each run."""
    return rc.Comparison(
        key="replay",
        values=REPLAYS,
        labels=REPLAYS,
        column="replay",
        envs=ENVS,
        seeds=tuple(seeds),
        title="Agent2-CNN, uniform (the paper's) against prioritized replay (PER)",
        figure_title="Agent2-CNN, {env}: prioritized vs uniform replay",
    )


def load_runs(roots: Path | Sequence[Path], replay: str, seeds: Sequence[int] = SEEDS) -> list[Run]:
    """The Agent2-CNN runs of ``seeds`` below ``roots`` that used ``replay``."""
    return rc.load_runs(roots, comparison(seeds), replay)


def same_env_version(runs: list[Run]) -> list[Run]:
    """Drop runs whose ``env.sim`` overrides differ from the PER runs' of the same case."""
    return rc.same_env_version(runs, comparison())


def run_row(run: Run) -> dict[str, Any]:
    """The table row of one run."""
    return {"env": run.env, "replay": run.arm, "seed": run.seed, **rc.curve_row(run)}


def comparison_table(runs: list[Run], seeds: Sequence[int] = SEEDS) -> pd.DataFrame:
    """One row per case, replay and seed; a run not found is a row with ``final_step`` NaN."""
    return rc.comparison_table(runs, comparison(seeds))[list(COLUMNS)]


def table_markdown(table: pd.DataFrame) -> str:
    """The table as Markdown, one section per case; missing runs read "pending"."""
    return rc.curves_markdown(table, comparison())


def plot_case(runs: list[Run], env: str, path: Path) -> Path:
    """Collision-free fraction and p̃ against steps for one case, PER and uniform."""
    return rc.plot_curves(runs, comparison(), [env], path)


def compare(
    uniform_root: Path | Sequence[Path],
    per_root: Path,
    out: Path,
    seeds: Sequence[int] = SEEDS,
    figures: bool = True,
) -> pd.DataFrame:
    """Write the table (and figures) under ``out``; return the table."""
    cmp = comparison(seeds)
    runs = rc.load_both(uniform_root, per_root, cmp)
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
