"""The one command that regenerates every result from the run directories.

Usage (from the repository root)::

    python -m experiments.aggregate [RUN_ROOTS ...] [--out results] [--docs docs/results.md]

Every run directory (a folder with an ``evaluations.csv``, docs/CONTRACTS.md) below the roots
(default: ``results/runs``) is read into one long DataFrame (:mod:`experiments.loading`). From
it, under ``--out``:

- ``table2.md`` / ``table2.csv``: the paper's Table II beside ours, with the seeds and the
  steps behind each cell (:func:`experiments.tables.table2`);
- ``late_training.md`` / ``.csv``: the last five evaluations of each seed beside its final one;
- ``learning_speed.md`` / ``.csv``: per seed the first evaluation at 99 % collision-free, and
  the worst evaluation once every seed of the variant had got there;
- ``before_after.md`` / ``.csv``: envs 0.1 (``results/archive/v0.1/runs``) against 0.2 over the
  same seeds;
- ``dips.md`` / ``.csv`` and ``figures/target_update_dips.png``: when the collision-free dips
  fall relative to the target-network updates (:mod:`experiments.dips`), for both versions;
- ``table_crossing.md`` / ``.csv``: TruckCrossing-v0's agents beside its reference driver and
  baselines (``results/crossing/baselines.csv``; :func:`experiments.tables.crossing_table`);
  the crossing is not in the paper, so Table II, the late-training, learning-speed,
  before/after and dips analyses leave its runs out (``runs.md`` and
  ``evaluations_all.csv`` list them);
- ``evaluations_all.csv``, ``runs.md`` and ``figures/*.png`` (paper Figs. 4-9, and the
  crossing's learning curves ``figures/crossing_*.png``);
- ``per/``: prioritized against uniform replay for Agent2-CNN (:mod:`experiments.per_comparison`),
  the PER runs from ``--per`` (default ``results/runs_per``) beside the uniform runs of the same
  seeds below the roots; runs still missing are "pending" rows;
- ``analysis/``: each shipped final model's failed evaluation episodes, replayed and classified
  (:mod:`experiments.collision_analysis`), and their summary by pattern
  (:mod:`experiments.failure_summary`). A model whose analysis is newer than the model is not
  replayed again (``--force-analysis`` replays all, ``--no-analysis`` none).

and the generated blocks of ``--docs`` (``table2``, ``crossing``, ``late``, ``learning``,
``before_after``, ``dips``, ``failures``, ``per``; a block the document lacks is skipped).
Runs of the ``smoke`` experiment are left out (``--exclude-experiment``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import pandas as pd

from experiments import dips as dips_mod
from experiments import figures, per_comparison, tables
from experiments.loading import (
    ARCHIVE_ROOT,
    CROSSING,
    CROSSING_BASELINES,
    DEFAULT_EXCLUDED,
    DEFAULT_ROOTS,
    PER_ROOT,
    REPO,
    RESULTS,
    NoRunsError,
    final_evaluations,
    load_evaluations,
    shown,
)
from experiments.run_dirs import check_roots

DEFAULT_DOC = REPO / "docs" / "results.md"
FIGURES = figures.FIGURES
CROSSING_FIGURES = figures.CROSSING_FIGURES
DIPS_FIGURE = "target_update_dips.png"


def analyse_failures(data: pd.DataFrame, out: Path, *, force: bool = False) -> Path | None:
    """Replay each final model's failed episodes into ``out`` and summarise them.

    Args:
        data: The long frame of the runs.
        out: The analysis folder (``failures_<env>_<variant>_seed<k>.csv/.md``, ``summary.md``).
        force: Replay also models whose analysis is newer than the model.

    Returns:
        The summary's path, or None when no run ships a final model.
    """
    from experiments import collision_analysis, failure_summary

    out.mkdir(parents=True, exist_ok=True)
    analysed = []
    for row in final_evaluations(data).itertuples(index=False):
        model = shown(Path(str(row.run_dir)) / "final_model.zip")
        if not model.is_file():
            continue
        stem = out / f"failures_{row.env}_{row.agent}-{row.net}_seed{row.seed}"
        csv = stem.with_suffix(".csv")
        analysed.append(csv)
        if not force and csv.is_file() and csv.stat().st_mtime >= model.stat().st_mtime:
            continue
        sim_options = collision_analysis.run_sim_options(model.parent)
        print(f"replaying the failures of {model}", flush=True)
        collision_analysis.write_analysis([model], str(row.env), 1000, stem, sim_options)
    if not analysed:
        return None
    return failure_summary.write_summary(shown(out), shown(out) / "summary.md")


def aggregate(
    roots: Sequence[Path],
    out: Path,
    *,
    band: str = "minmax",
    figures_on: bool = True,
    docs: Path | None = None,
    archive: Path | None = None,
    analysis: bool = False,
    force_analysis: bool = False,
    exclude_experiments: Iterable[str] = DEFAULT_EXCLUDED,
    per: Path | None = None,
    crossing_baselines: Path | None = CROSSING_BASELINES,
) -> pd.DataFrame:
    """Regenerate every output from the run directories below ``roots``.

    Args:
        roots: Folders holding run directories.
        out: Output folder (see the module doc).
        band: ``"minmax"`` or ``"std"``, the band drawn around the mean over seeds.
        figures_on: Whether to draw the figures.
        docs: A markdown file whose generated blocks are replaced.
        archive: The 0.1 runs for the before/after table and the dips (None: leave out).
        analysis: Whether to replay and classify the final models' failures.
        force_analysis: Replay every model, also those already analysed.
        exclude_experiments: Experiments whose runs are left out (default: ``smoke``).
        per: The prioritized-replay runs, compared with the uniform runs below ``roots``
            (None: no comparison).
        crossing_baselines: The crossing's reference and baselines, set beside its agents
            (None or a missing file: the agents' rows only).

    Returns:
        The Table II DataFrame.

    Raises:
        NoRunsError: If no evaluations.csv is found below ``roots``.
    """
    excluded = list(exclude_experiments)
    data = load_evaluations(roots, excluded)
    out.mkdir(parents=True, exist_ok=True)
    blocks: dict[str, str] = {}

    # The paper's analyses cover its cases; the crossing has its own table and figures.
    grid = data[data["env"] != CROSSING]
    table = tables.table2(grid)
    blocks["table2"] = tables.table2_markdown(table, grid["run_dir"].nunique())
    table.to_csv(out / "table2.csv", index=False)
    (out / "table2.md").write_text(
        "# Table II: our runs beside the paper's\n\n" + blocks["table2"], encoding="utf-8"
    )

    crossing_runs = int(data.loc[data["env"] == CROSSING, "run_dir"].nunique())
    baselines = (
        pd.read_csv(crossing_baselines)
        if crossing_baselines is not None and crossing_baselines.is_file()
        else None
    )
    crossing = tables.crossing_table(data, baselines)
    blocks["crossing"] = tables.crossing_markdown(crossing, crossing_runs)
    crossing.to_csv(out / "table_crossing.csv", index=False)
    (out / "table_crossing.md").write_text(
        "# TruckCrossing-v0: our runs beside the reference driver and the baselines\n\n"
        + blocks["crossing"],
        encoding="utf-8",
    )

    late = tables.late_training(grid)
    blocks["late"] = tables.late_training_markdown(late)
    late.to_csv(out / "late_training.csv", index=False)
    (out / "late_training.md").write_text(
        "# The end of training: the last evaluations beside the final one\n\n" + blocks["late"],
        encoding="utf-8",
    )

    speed = tables.learning_speed(grid)
    blocks["learning"] = tables.learning_speed_markdown(speed)
    speed.to_csv(out / "learning_speed.csv", index=False)
    (out / "learning_speed.md").write_text(
        "# How soon the seeds learn: the first evaluation at 99 % collision-free\n\n"
        + blocks["learning"],
        encoding="utf-8",
    )

    before = (
        load_evaluations([archive], excluded, required=False)
        if archive is not None
        else pd.DataFrame()
    )
    ba = tables.before_after(before, grid)
    blocks["before_after"] = tables.before_after_markdown(ba)
    ba.to_csv(out / "before_after.csv", index=False)
    (out / "before_after.md").write_text(
        "# Envs 0.1 against 0.2, over the same seeds\n\n" + blocks["before_after"],
        encoding="utf-8",
    )

    versions: dict[str, Sequence[Path]] = {"0.2": roots}
    if archive is not None:
        versions = {"0.1": [archive], **versions}
    evals = dips_mod.analyse(versions, out / "dips", figure=False, exclude_envs=(CROSSING,))
    blocks["dips"] = dips_mod.dips_markdown(evals)

    data.to_csv(out / "evaluations_all.csv", index=False)
    (out / "runs.md").write_text(tables.runs_markdown(data), encoding="utf-8")
    if figures_on:
        figures.make_figures(data, out / "figures", band)
        dips_mod.plot_dips(evals, out / "figures" / DIPS_FIGURE)

    if per is not None:
        per_table = per_comparison.compare(roots, per, out / "per", figures=figures_on)
        blocks["per"] = per_comparison.table_markdown(per_table)

    if analysis:
        summary = analyse_failures(data, out / "analysis", force=force_analysis)
        if summary is not None:
            blocks["failures"] = summary.read_text(encoding="utf-8").split("\n", 1)[1]

    if docs is not None:
        for name, markdown in blocks.items():
            tables.embed_block(docs, name, markdown)
    return table


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse the command line."""
    parser = argparse.ArgumentParser(
        description="Regenerate Table II, the figures and the analyses from the run directories."
    )
    parser.add_argument(
        "roots",
        nargs="*",
        type=Path,
        help="folders holding run directories (default: results/runs of the repository)",
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help="output folder")
    parser.add_argument(
        "--docs",
        type=Path,
        default=DEFAULT_DOC,
        metavar="MD",
        help="markdown file whose generated blocks are replaced (default: docs/results.md)",
    )
    parser.add_argument("--no-docs", action="store_true", help="leave the docs alone")
    parser.add_argument(
        "--archive",
        type=Path,
        default=ARCHIVE_ROOT,
        help="the envs 0.1 runs for the before/after table (default: results/archive/v0.1/runs)",
    )
    parser.add_argument(
        "--per",
        type=Path,
        default=PER_ROOT,
        help="the prioritized-replay runs (default: results/runs_per)",
    )
    parser.add_argument("--no-per", action="store_true", help="skip the PER comparison")
    parser.add_argument(
        "--band", choices=("minmax", "std"), default="minmax", help="band around the mean"
    )
    parser.add_argument("--no-figures", action="store_true", help="write the tables only")
    parser.add_argument(
        "--no-analysis", action="store_true", help="do not replay the final models' failures"
    )
    parser.add_argument(
        "--force-analysis", action="store_true", help="replay also the models already analysed"
    )
    parser.add_argument(
        "--exclude-experiment",
        action="append",
        default=None,
        metavar="NAME",
        help="leave out runs of this experiment (repeatable; default: smoke; '' = none)",
    )
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    args = parse_args(argv)
    roots = args.roots or list(DEFAULT_ROOTS)
    try:
        # Roots named on the command line must exist; the defaults may not exist yet.
        check_roots(args.roots)
        table = aggregate(
            roots,
            args.out,
            band=args.band,
            figures_on=not args.no_figures,
            docs=None if args.no_docs else args.docs,
            archive=args.archive if args.archive.is_dir() else None,
            analysis=not args.no_analysis,
            force_analysis=args.force_analysis,
            exclude_experiments=[e for e in (args.exclude_experiment or DEFAULT_EXCLUDED) if e],
            per=None if args.no_per else args.per,
        )
    except (NoRunsError, NotADirectoryError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    n_cells = int((table["n_seeds"] > 0).sum())
    print(f"wrote {args.out / 'table2.md'} ({n_cells}/{len(table)} variants with runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
