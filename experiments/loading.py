"""Every run's ``evaluations.csv`` below some roots as one long DataFrame.

A run directory is a folder with an ``evaluations.csv`` (docs/CONTRACTS.md); which run it is
(env, agent, net, seed) comes from :func:`experiments.run_dirs.read_run_info`. The same run
found under two roots (e.g. ``multirun/`` and its copy in ``results/runs/``) counts once: the
copy with the most evaluation steps wins, then the first root given.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from experiments.run_dirs import EVALUATIONS_CSV, find_run_dirs, read_run_info

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results"
DEFAULT_ROOTS = (RESULTS / "runs",)
"""Where the runs of the current envs are looked for when no root is given."""
PER_ROOT = RESULTS / "runs_per"
"""The prioritized-replay runs, kept apart from the grid's uniform runs."""
ARCHIVE_ROOT = RESULTS / "archive" / "v0.1" / "runs"
"""The runs of envs 0.1, the "before" of the before/after table."""
DEFAULT_EXCLUDED = ("smoke",)
"""Experiments whose runs never enter the results (``experiment_name`` of the run config)."""

ID_COLUMNS = ("env", "agent", "net", "seed")
VARIANTS: dict[str, tuple[tuple[str, str], ...]] = {
    "highway": (("agent1", "cnn"), ("agent2", "cnn"), ("agent1", "fcnn"), ("agent2", "fcnn")),
    "overtake": (("agent1", "cnn"), ("agent2", "cnn")),
}
"""The variants of Table II per scenario, in the paper's row order."""

PAPER_TABLE2: dict[tuple[str, str, str], tuple[float, float]] = {
    ("highway", "agent1", "cnn"): (1.00, 1.01),
    ("highway", "agent2", "cnn"): (1.00, 1.10),
    ("highway", "agent1", "fcnn"): (0.98, 0.98),
    ("highway", "agent2", "fcnn"): (0.86, 0.96),
    ("overtake", "agent1", "cnn"): (1.00, 1.06),
    ("overtake", "agent2", "cnn"): (1.00, 1.11),
}
"""Paper Table II: (collision-free fraction, p̃) per (env, agent, net)."""

ENV_TITLES = {"highway": "Highway", "overtake": "Overtaking", "crossing": "Crossing"}

CROSSING = "crossing"
"""The TruckCrossing-v0 case, which is not in the paper: it has its own table, not a column of
Table II."""
CROSSING_VARIANTS: tuple[tuple[str, str], ...] = (("agent2", "cnn"),)
"""The crossing's variants (Agent2 actions only, docs/environments.md "TruckCrossing-v0")."""
CASE_VARIANTS: dict[str, tuple[tuple[str, str], ...]] = {**VARIANTS, CROSSING: CROSSING_VARIANTS}
"""The variants drawn in each case's learning curves."""
CROSSING_BASELINES = RESULTS / "crossing" / "baselines.csv"
"""The crossing's reference driver and rule-based baselines on the 1,000 evaluation episodes
(``experiments/crossing_baselines.py``), set beside the agents' rows."""


class NoRunsError(FileNotFoundError):
    """No ``evaluations.csv`` was found below the given roots."""


def shown(path: Path) -> Path:
    """``path`` relative to the repository when it lies inside it (for commands in outputs)."""
    try:
        return Path(path).resolve().relative_to(REPO)
    except ValueError:
        return Path(path)


def variant_label(agent: str, net: str) -> str:
    """The paper's name of a variant, e.g. ``Agent1-CNN``."""
    return f"{agent.capitalize()}-{net.upper()}"


def load_evaluations(
    roots: Sequence[Path],
    exclude_experiments: Iterable[str] = DEFAULT_EXCLUDED,
    *,
    required: bool = True,
) -> pd.DataFrame:
    """Read every run's evaluations.csv below ``roots`` into one long DataFrame.

    Args:
        roots: Folders searched recursively for run directories, in order of preference.
        exclude_experiments: Runs whose config names one of these experiments are skipped
            (by default the ``smoke`` test runs, which would otherwise count as seeds).
        required: Whether finding no run is an error; else an empty frame is returned.

    Returns:
        One row per evaluation, columns ``env, agent, net, seed, timesteps, <metrics...>,
        run_dir``, sorted by variant, seed and timesteps. Repeated timesteps within a run (a
        resumed run that evaluated a point twice) keep the last row.

    Raises:
        NoRunsError: If ``required`` and no run directory with evaluation rows is found.
    """
    roots = [Path(r) for r in roots]
    excluded = set(exclude_experiments)
    chosen: dict[tuple[str, str, str, int], tuple[int, int, pd.DataFrame, Path]] = {}
    for root_rank, root in enumerate(roots):
        for run_dir in find_run_dirs([root]):
            try:
                info = read_run_info(run_dir)
            except ValueError as err:
                warnings.warn(f"skipping {run_dir}: {err}", stacklevel=2)
                continue
            if info.experiment in excluded:
                continue
            # The key has no replay, safety or algo: a PER, shielded or ensemble run would pass
            # for a grid seed. ``safety`` is "off"/"rules"/"on", or False/True in runs made
            # before the modes.
            safety = info.record.get("safety")
            if info.replay != "uniform" or safety not in (None, False, "off") or info.algo != "dqn":
                warnings.warn(
                    f"skipping {run_dir}: not a grid run (replay {info.replay!r}, safety "
                    f"{safety!r}, algo {info.algo!r}); PER runs are compared by "
                    "experiments.per_comparison, shielded runs by experiments.run_comparison, "
                    "ensemble runs by experiments.ensemble_report",
                    stacklevel=2,
                )
                continue
            try:
                frame = pd.read_csv(run_dir / EVALUATIONS_CSV)
            except pd.errors.EmptyDataError:
                frame = pd.DataFrame()
            if frame.empty or "timesteps" not in frame.columns:
                warnings.warn(f"skipping {run_dir}: no evaluation rows yet", stacklevel=2)
                continue
            frame = frame.drop_duplicates("timesteps", keep="last")
            final = int(frame["timesteps"].max())
            best = chosen.get(info.key)
            # More evaluation steps first, then the earlier root (results/runs before multirun).
            wins = best is None or (final, -root_rank) > (best[0], -best[1])
            if best is not None:
                used, ignored = (run_dir, best[3]) if wins else (best[3], run_dir)
                warnings.warn(
                    f"duplicate run {info.key}: using {used}, ignoring {ignored}", stacklevel=2
                )
            if wins:
                for col, value in zip(ID_COLUMNS, info.key, strict=True):
                    frame[col] = value
                frame["run_dir"] = str(run_dir)
                chosen[info.key] = (final, root_rank, frame, run_dir)
    if not chosen:
        if not required:
            return pd.DataFrame(columns=[*ID_COLUMNS, "timesteps", "run_dir"])
        where = ", ".join(str(r) for r in roots) or "(no roots given)"
        raise NoRunsError(
            f"no {EVALUATIONS_CSV} found under {where} (runs of the experiments "
            f"{sorted(excluded)} are left out). Train first (docs/sweeps.md) or pass "
            "the folders holding the run directories as arguments."
        )
    # The paper's cases first: a case's own columns (the crossing's forced_braking) then come
    # after theirs, and their columns (the action shares the figures draw) keep their order.
    order = sorted(chosen, key=lambda k: (k[0] not in VARIANTS, k))
    data = pd.concat([chosen[k][2] for k in order], ignore_index=True)
    metrics = [c for c in data.columns if c not in (*ID_COLUMNS, "timesteps", "run_dir")]
    data = data[[*ID_COLUMNS, "timesteps", *metrics, "run_dir"]]
    data["seed"] = data["seed"].astype(int)
    data["timesteps"] = data["timesteps"].astype(np.int64)
    return data.sort_values([*ID_COLUMNS, "timesteps"], ignore_index=True)


def final_evaluations(data: pd.DataFrame) -> pd.DataFrame:
    """Each run's last evaluation (the row with the most timesteps per env/agent/net/seed)."""
    if data.empty:
        return data.copy()
    idx = data.groupby(list(ID_COLUMNS), sort=True)["timesteps"].idxmax()
    return data.loc[idx.to_numpy()].reset_index(drop=True)


def first_step(frame: pd.DataFrame, column: str, threshold: float) -> float:
    """The first evaluation step at which ``column >= threshold`` (NaN if never).

    Args:
        frame: One run's evaluations, sorted by ``timesteps``.
        column: The evaluated quantity, e.g. ``collision_free``.
        threshold: The value to reach; a tolerance of 1e-12 absorbs the rounding of a
            fraction of the evaluation episodes.
    """
    hit = frame.loc[frame[column] >= threshold - 1e-12, "timesteps"]
    return float(hit.iloc[0]) if len(hit) else math.nan


def cell_rows(data: pd.DataFrame, env: str, agent: str, net: str) -> pd.DataFrame:
    """The rows of one variant in one scenario."""
    if data.empty:
        return data
    return data[(data["env"] == env) & (data["agent"] == agent) & (data["net"] == net)]


def curve_stats(data: pd.DataFrame, column: str) -> pd.DataFrame:
    """Statistics over seeds of one metric at each evaluation step.

    Args:
        data: Rows of one variant (several seeds, possibly of different lengths).
        column: The metric column.

    Returns:
        Indexed by ``timesteps``: ``mean, std, min, max, n`` over the seeds that reached that
        step (std with ddof = 0, so a single seed gives a zero-width band).
    """
    grouped = data.groupby("timesteps")[column]
    stats = grouped.agg(["mean", "min", "max", "count"]).rename(columns={"count": "n"})
    stats["std"] = grouped.std(ddof=0)
    return stats


def pi_histogram_columns(columns: Iterable[str]) -> list[str]:
    """The ``pi_hist/<i>`` columns, ordered by bin index."""
    hist = [c for c in columns if c.startswith("pi_hist/")]
    return sorted(hist, key=lambda c: int(c.split("/", 1)[1]))


def action_share_columns(rows: pd.DataFrame) -> list[str]:
    """The ``action_share/<name>`` columns that hold values for these rows, in file order."""
    return [c for c in rows.columns if c.startswith("action_share/") and rows[c].notna().any()]


_DONE_LINE = re.compile(r"done: [\d,]+ steps in (\d+):(\d\d):(\d\d)")


def wall_minutes(run_dir: Path) -> float | None:
    """Training wall time [min] of a run, or None for an unfinished one.

    From ``run.json``'s ``wall_time_s`` when the run is finished, else from the closing line
    of ``run.log`` (runs written before run.json existed).
    """
    import json

    meta = run_dir / "run.json"
    if meta.is_file():
        try:
            info = json.loads(meta.read_text(encoding="utf-8"))
        except ValueError:
            info = {}
        if info.get("status") == "finished" and info.get("wall_time_s") is not None:
            return float(info["wall_time_s"]) / 60.0
    log = run_dir / "run.log"
    if not log.is_file():
        return None
    found = _DONE_LINE.findall(log.read_text(encoding="utf-8", errors="replace"))
    if not found:
        return None
    h, m, s = (int(x) for x in found[-1])
    return h * 60 + m + s / 60


_RESUME_LINE = re.compile(r"resuming from \S+ \(step ([\d,]+),")


def resumed_at(run_dir: Path) -> list[int]:
    """The steps from which a run was continued (``resume=true``), in order [steps].

    Read from the ``resuming from ...`` lines that ``truck_lanes.run`` writes to ``run.log``
    at each restart from a checkpoint; empty for a run trained in one go or without a log.
    """
    log = run_dir / "run.log"
    if not log.is_file():
        return []
    text = log.read_text(encoding="utf-8", errors="replace")
    return [int(x.replace(",", "")) for x in _RESUME_LINE.findall(text)]
