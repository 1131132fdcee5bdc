"""The paper's figures from the long frame of :mod:`experiments.loading`.

Each learning curve is the mean over seeds with a band (min–max or ±1 std) drawn by one
function, :func:`plot_mean_band`; a seed counts at a step only if its run reached that step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from experiments.loading import (
    CASE_VARIANTS,
    CROSSING,
    ENV_TITLES,
    action_share_columns,
    cell_rows,
    curve_stats,
    final_evaluations,
    pi_histogram_columns,
    variant_label,
)

FIGURES = {
    "highway_collision_free.png": "collision-free episodes during training, highway (Fig. 4)",
    "highway_performance_index.png": "performance index p̃ during training, highway (Fig. 5)",
    "highway_pi_histogram.png": "final p̃ histograms of Agent1-CNN and Agent2-CNN (Fig. 6)",
    "highway_action_shares.png": "action shares of Agent1-CNN and Agent2-CNN (Fig. 7)",
    "overtake_collision_free.png": "collision-free episodes during training, overtaking (Fig. 8)",
    "overtake_performance_index.png": "performance index p̃_o during training, overtaking (Fig. 9)",
}
"""The figures written under ``<out>/figures``, with what each shows (paper figure number in
the order of the paper's source)."""

CROSSING_FIGURES = {
    "crossing_collision_free.png": "collision-free episodes during training, crossing",
    "crossing_performance_index.png": "performance index p̃ during training, crossing",
    "crossing_forced_braking.png": "forced-braking events per episode during training, crossing",
}
"""The crossing's figures (not in the paper), also written under ``<out>/figures``."""


def pyplot() -> Any:
    """Import matplotlib lazily, with a non-interactive backend."""
    try:
        import matplotlib
    except ImportError as err:  # pragma: no cover - depends on the install
        raise SystemExit(
            "matplotlib is needed for the figures: pip install 'truck_lanes[experiments]'"
        ) from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def band_text(band: str) -> str:
    """How the band around the mean is described in a legend."""
    return "min–max over seeds" if band == "minmax" else "±1 std over seeds"


def plot_mean_band(
    ax: Any,
    rows: pd.DataFrame,
    column: str,
    *,
    band: str,
    scale: float,
    label: str,
    alpha: float = 0.2,
) -> None:
    """One curve: the mean over seeds of ``column`` at each step, with its band.

    Args:
        ax: The matplotlib axes.
        rows: Rows of one variant (several seeds).
        column: The metric.
        band: ``"minmax"`` or ``"std"``.
        scale: Factor applied to the values (100 for percent).
        label: Legend entry of the mean line.
        alpha: Opacity of the band.
    """
    stats = curve_stats(rows, column)
    x = stats.index.to_numpy(dtype=float) / 1e6
    if band == "std":
        lo, hi = stats["mean"] - stats["std"], stats["mean"] + stats["std"]
    else:
        lo, hi = stats["min"], stats["max"]
    (line,) = ax.plot(x, stats["mean"].to_numpy() * scale, label=label)
    ax.fill_between(
        x,
        lo.to_numpy() * scale,
        hi.to_numpy() * scale,
        color=line.get_color(),
        alpha=alpha,
        linewidth=0,
    )


def no_data(ax: Any, text: str = "no runs yet") -> None:
    """Say on an empty axes that there is nothing to show."""
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def save(fig: Any, path: Path) -> Path:
    """Write ``fig`` as a PNG and close it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    pyplot().close(fig)
    return path


def _plot_curves(ax: Any, data: pd.DataFrame, env: str, column: str, band: str, scale: float):
    plotted = False
    for agent, net in CASE_VARIANTS.get(env, ()):
        rows = cell_rows(data, env, agent, net)
        if rows.empty or column not in rows:
            continue
        n = rows["seed"].nunique()
        label = f"{variant_label(agent, net)} (n={n})"
        plot_mean_band(ax, rows, column, band=band, scale=scale, label=label)
        plotted = True
    if plotted:
        ax.legend(
            loc="best", fontsize="small", title=f"mean, {band_text(band)}", title_fontsize="small"
        )
    else:
        no_data(ax)
    ax.set_xlabel("training steps [millions]")
    ax.grid(alpha=0.3)


def plot_learning_curves(data: pd.DataFrame, fig_dir: Path, env: str, band: str) -> list[Path]:
    """Collision-free fraction and p̃ vs training steps, one line per variant (Figs. 4/5, 8/9).

    Args:
        data: The long DataFrame of :func:`experiments.loading.load_evaluations`.
        fig_dir: Folder to write the PNGs to.
        env: ``"highway"``, ``"overtake"`` or ``"crossing"``.
        band: ``"minmax"`` or ``"std"``, the shaded band around the mean over seeds.

    Returns:
        The two written paths (three for the crossing, with its forced-braking events).
    """
    plt = pyplot()
    title = ENV_TITLES.get(env, env)
    pi_name = "p̃_o" if env == "overtake" else "p̃"
    out = []
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    _plot_curves(ax, data, env, "collision_free", band, 100.0)
    ax.set_ylabel("collision-free episodes [%]")
    ax.set_title(f"{title}: collision-free evaluation episodes")
    out.append(save(fig, fig_dir / f"{env}_collision_free.png"))

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    _plot_curves(ax, data, env, "performance_index", band, 1.0)
    ax.axhline(1.0, color="0.3", linestyle="--", linewidth=0.8)
    ax.set_ylabel(f"performance index {pi_name}")
    ax.set_title(f"{title}: performance index")
    out.append(save(fig, fig_dir / f"{env}_performance_index.png"))
    if env == CROSSING:
        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        _plot_curves(ax, data, env, "forced_braking", band, 1.0)
        ax.set_ylabel("forced-braking events per episode")
        ax.set_title(f"{title}: priority cars forced to brake harder than 4 m/s²")
        out.append(save(fig, fig_dir / f"{env}_forced_braking.png"))
    return out


def plot_pi_histograms(data: pd.DataFrame, fig_dir: Path, env: str = "highway") -> Path:
    """Histogram of p̃ at the end of training for Agent1-CNN and Agent2-CNN (Fig. 6).

    The counts are the ``pi_hist/<i>`` columns of each seed's final evaluation, summed over
    seeds; the bins are the evaluation harness's own ``PI_HIST_EDGES``.

    Args:
        data: The long DataFrame of :func:`experiments.loading.load_evaluations`.
        fig_dir: Folder to write the PNG to.
        env: Scenario to take the runs from.

    Returns:
        The written path.

    Raises:
        ValueError: If the runs hold another number of bins than the harness has.
    """
    from truck_lanes.envs import PI_HIST_EDGES  # lazy: the tables need no simulator

    plt = pyplot()
    final = final_evaluations(data)
    cols = pi_histogram_columns(final.columns)
    edges = np.asarray(PI_HIST_EDGES, dtype=float)
    if cols and len(cols) != len(edges) - 1:
        raise ValueError(
            f"the runs hold {len(cols)} pi_hist bins, the harness's PI_HIST_EDGES "
            f"{len(edges) - 1}: they were written by another version"
        )
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6), sharey=True)
    for ax, agent in zip(axes, ("agent1", "agent2"), strict=True):
        rows = cell_rows(final, env, agent, "cnn")
        ax.set_title(f"{variant_label(agent, 'cnn')}, final evaluation")
        ax.set_xlabel("performance index p̃")
        if rows.empty or not cols:
            no_data(ax)
            continue
        counts = rows[cols].fillna(0).sum(axis=0).to_numpy(dtype=float)
        ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", edgecolor="white")
        ax.axvline(1.0, color="0.3", linestyle="--", linewidth=0.8)
        ax.text(
            0.02,
            0.95,
            f"{len(rows)} seeds, {int(counts.sum())} episodes",
            transform=ax.transAxes,
            va="top",
            fontsize="small",
        )
    axes[0].set_ylabel("episodes (summed over seeds)")
    return save(fig, fig_dir / f"{env}_pi_histogram.png")


def plot_action_shares(
    data: pd.DataFrame, fig_dir: Path, env: str = "highway", band: str = "minmax"
) -> Path:
    """Share of each action during training for Agent1-CNN and Agent2-CNN (Fig. 7).

    Agent1's "stay" action is left out, as in the paper, since it dwarfs the lane changes.

    Args:
        data: The long DataFrame of :func:`experiments.loading.load_evaluations`.
        fig_dir: Folder to write the PNG to.
        env: Scenario to take the runs from.
        band: ``"minmax"`` or ``"std"``, the shaded band around the mean over seeds.

    Returns:
        The written path.
    """
    plt = pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(6.4, 6.4))
    for ax, agent in zip(axes, ("agent1", "agent2"), strict=True):
        rows = cell_rows(data, env, agent, "cnn")
        title = f"{variant_label(agent, 'cnn')}: actions chosen in evaluation"
        if agent == "agent1":
            title += " (without 'stay')"
        ax.set_title(title)
        ax.set_xlabel("training steps [millions]")
        ax.set_ylabel("share of actions [%]")
        skip = "action_share/stay" if agent == "agent1" else None
        cols = [c for c in action_share_columns(rows) if c != skip] if len(rows) else []
        if not cols:
            no_data(ax)
            continue
        for col in cols:
            plot_mean_band(
                ax, rows, col, band=band, scale=100.0, label=col.split("/", 1)[1], alpha=0.15
            )
        ax.legend(loc="best", fontsize="small", ncol=3)
        ax.grid(alpha=0.3)
    return save(fig, fig_dir / f"{env}_action_shares.png")


def make_figures(data: pd.DataFrame, fig_dir: Path, band: str = "minmax") -> list[Path]:
    """Write every figure of :data:`FIGURES` and :data:`CROSSING_FIGURES`.

    A figure without runs says so, so links work.

    Args:
        data: The long DataFrame of :func:`experiments.loading.load_evaluations`.
        fig_dir: Folder to write the PNGs to.
        band: ``"minmax"`` or ``"std"``, the band drawn around the mean over seeds.

    Returns:
        The written paths.
    """
    paths = plot_learning_curves(data, fig_dir, "highway", band)
    paths.append(plot_pi_histograms(data, fig_dir, "highway"))
    paths.append(plot_action_shares(data, fig_dir, "highway", band))
    paths += plot_learning_curves(data, fig_dir, "overtake", band)
    paths += plot_learning_curves(data, fig_dir, CROSSING, band)
    return paths
