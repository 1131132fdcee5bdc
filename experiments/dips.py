"""When do the collision-free dips fall relative to the hard target-network updates?

The Double DQN copies the online network into the target network every
``train.target_update_interval`` env steps (30k, the paper's N_update), counted from step 0,
and the harness evaluates every ``eval.freq`` steps (50k). An evaluation at step ``t`` runs
before that step's target copy (SB3 calls the callbacks before the algorithm's own step
hook), so it sees a network that has trained ``phase = ((t - 1) mod interval) + 1`` steps
against the current target: at 30k and 50k the phases cycle 20k, 10k, 30k, each a third of
the evaluations.

A *dip* is an evaluation, from ``start`` steps on, whose collision-free fraction lies at
least ``depth`` below both of its neighbours: one bad evaluation that recovers at the next.
If the target copies caused the dips, the dips (and the mean drop below the neighbours)
would pile up at one phase.

Usage::

    python -m experiments.dips [ROOT ...] [--depth 0.1] [--start 500000] [--out results/dips]

By default it reads the 0.1 archive and results/runs; ``python -m experiments.aggregate``
runs it too.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from experiments.loading import (
    ARCHIVE_ROOT,
    DEFAULT_ROOTS,
    ENV_TITLES,
    ID_COLUMNS,
    RESULTS,
    load_evaluations,
    variant_label,
)

DEPTH = 0.1
"""A dip lies at least this far below both neighbouring evaluations [collision-free fraction]."""
START = 500_000
"""Dips are looked for from this step on, after ε has reached its final value [steps]."""
DEFAULT_TARGET_INTERVAL = 30_000
DEFAULT_EVAL_FREQ = 50_000


def run_intervals(run_dir: Path) -> tuple[int, int]:
    """``(target_update_interval, eval_freq)`` of a run, from its ``.hydra/config.yaml``."""
    path = Path(run_dir) / ".hydra" / "config.yaml"
    cfg: Any = yaml.safe_load(path.read_text(encoding="utf-8")) if path.is_file() else None
    cfg = cfg if isinstance(cfg, dict) else {}
    train, ev = cfg.get("train") or {}, cfg.get("eval") or {}
    return (
        int(train.get("target_update_interval", DEFAULT_TARGET_INTERVAL)),
        int(ev.get("freq", DEFAULT_EVAL_FREQ)),
    )


def phase(timesteps: np.ndarray, interval: int) -> np.ndarray:
    """Steps trained against the current target at an evaluation at ``timesteps`` [steps]."""
    return (np.asarray(timesteps, dtype=np.int64) - 1) % interval + 1


def evaluations_with_phase(
    data: pd.DataFrame, version: str, start: int = START, depth: float = DEPTH
) -> pd.DataFrame:
    """Every inner evaluation from ``start`` on, with its phase, drop and dip flag.

    Args:
        data: The long frame of :func:`experiments.loading.load_evaluations`.
        version: A label for the runs (e.g. ``"0.1"``), copied into the rows.
        start: First step considered [steps].
        depth: Dip depth (see the module doc).

    Returns:
        Columns ``version, env, agent, net, seed, timesteps, collision_free, phase,
        drop`` (the mean of the two neighbours minus the evaluation) and ``dip``.
    """
    parts = []
    for key, run in data.groupby(list(ID_COLUMNS), sort=True):
        run = run.sort_values("timesteps")
        interval, _ = run_intervals(Path(str(run["run_dir"].iloc[0])))
        t = run["timesteps"].to_numpy()
        cf = run["collision_free"].to_numpy(dtype=float)
        if len(t) < 3:
            continue
        inner = np.arange(1, len(t) - 1)
        below = np.minimum(cf[inner - 1], cf[inner + 1]) - cf[inner]
        frame = pd.DataFrame(
            {
                "version": version,
                **{c: v for c, v in zip(ID_COLUMNS, key, strict=True)},
                "timesteps": t[inner],
                "collision_free": cf[inner],
                "phase": phase(t[inner], interval),
                "drop": 0.5 * (cf[inner - 1] + cf[inner + 1]) - cf[inner],
                "dip": below >= depth - 1e-12,
            }
        )
        parts.append(frame[frame["timesteps"] >= start])
    if not parts:
        return pd.DataFrame(
            columns=["version", *ID_COLUMNS, "timesteps", "collision_free", "phase", "drop", "dip"]
        )
    return pd.concat(parts, ignore_index=True)


def phase_table(evals: pd.DataFrame) -> pd.DataFrame:
    """Per version, scenario, variant and phase: evaluations, dips, mean drop."""
    if evals.empty:
        return pd.DataFrame()
    g = evals.groupby(["version", "env", "agent", "net", "phase"], sort=True)
    table = g.agg(
        evaluations=("dip", "size"),
        dips=("dip", "sum"),
        mean_drop=("drop", "mean"),
        worst=("collision_free", "min"),
    ).reset_index()
    table["dips"] = table["dips"].astype(int)
    return table


def dip_list(evals: pd.DataFrame) -> pd.DataFrame:
    """The dips themselves, one row each."""
    cols = ["version", *ID_COLUMNS, "timesteps", "collision_free", "phase", "drop"]
    return evals.loc[evals["dip"], cols].reset_index(drop=True)


def dips_markdown(evals: pd.DataFrame, depth: float = DEPTH, start: int = START) -> str:
    """The phase table and the list of dips, as markdown."""
    if evals.empty:
        return "No run has evaluations to analyse yet.\n"
    table = phase_table(evals)
    phases = sorted(int(p) for p in table["phase"].unique())
    head = ["runs", "case", "Variant", "seeds"]
    head += [f"dips / evaluations at {p // 1000}k" for p in phases]
    head += [f"mean drop at {p // 1000}k [points]" for p in phases]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (version, env, agent, net), part in table.groupby(
        ["version", "env", "agent", "net"], sort=True
    ):
        by_phase = part.set_index("phase")
        n_seeds = evals[
            (evals["version"] == version)
            & (evals["env"] == env)
            & (evals["agent"] == agent)
            & (evals["net"] == net)
        ]["seed"].nunique()
        cells = [str(version), ENV_TITLES.get(str(env), str(env)), variant_label(agent, net)]
        cells.append(str(n_seeds))
        for p in phases:
            if p in by_phase.index:
                r = by_phase.loc[p]
                cells.append(f"{int(r['dips'])} / {int(r['evaluations'])}")
            else:
                cells.append("–")
        for p in phases:
            cells.append(
                f"{100 * by_phase.loc[p, 'mean_drop']:+.2f}" if p in by_phase.index else "–"
            )
        lines.append("| " + " | ".join(cells) + " |")
    total = evals.groupby(["version", "phase"])["dip"].agg(["sum", "size"])
    summary = []
    for version in sorted(evals["version"].unique()):
        part = total.loc[version]
        shares = ", ".join(
            f"{int(part.loc[p, 'sum'])} of {int(part.loc[p, 'size'])} at {p // 1000}k"
            for p in part.index
        )
        summary.append(f"- {version}: {int(part['sum'].sum())} dips ({shares})")
    dips = dip_list(evals)
    listed = [
        f"| {r.version} | {ENV_TITLES.get(str(r.env), str(r.env))} | "
        f"{variant_label(str(r.agent), str(r.net))} | {r.seed} | {int(r.timesteps):,} | "
        f"{100 * r.collision_free:.1f} % | {int(r.phase) // 1000}k | {100 * r.drop:.1f} |"
        for r in dips.itertuples(index=False)
    ]
    text = "\n".join(lines) + "\n\nAll runs together:\n\n" + "\n".join(summary) + "\n"
    if listed:
        text += (
            "\n| runs | case | Variant | seed | step | collision-free | phase | drop [points] |\n"
            "|---|---|---|---|---|---|---|---|\n" + "\n".join(listed) + "\n"
        )
    text += (
        f"\nA dip: an evaluation from {start // 1000}k steps on at least {100 * depth:.0f} "
        "points of collision-free episodes below both neighbouring evaluations. Phase: the "
        "steps the network had trained against the current target network when it was "
        "evaluated (hard copies every target_update_interval steps from step 0; the "
        "evaluation runs before that step's copy). Mean drop: the mean of the two "
        "neighbouring evaluations minus the evaluation, over every evaluation at that "
        "phase. Generated by `python -m experiments.dips` (also run by "
        "`python -m experiments.aggregate`).\n"
    )
    return text


def plot_dips(evals: pd.DataFrame, path: Path) -> Path:
    """Drop below the neighbours against the phase, per version (one panel each)."""
    from experiments.figures import no_data, pyplot, save

    plt = pyplot()
    versions = sorted(evals["version"].unique()) if not evals.empty else ["runs"]
    fig, axes = plt.subplots(1, len(versions), figsize=(4.2 * len(versions), 3.6), sharey=True)
    axes = np.atleast_1d(axes)
    rng = np.random.default_rng(0)
    for ax, version in zip(axes, versions, strict=True):
        part = evals[evals["version"] == version] if not evals.empty else evals
        ax.set_title(f"envs {version}")
        ax.set_xlabel("steps against the current target at the evaluation [k]")
        if part.empty:
            no_data(ax)
            continue
        for env, marker in (("highway", "o"), ("overtake", "s")):
            sel = part[part["env"] == env]
            if sel.empty:
                continue
            jitter = rng.uniform(-1.5, 1.5, len(sel))
            ax.scatter(
                sel["phase"] / 1000 + jitter,
                100 * sel["drop"],
                s=10,
                alpha=0.5,
                marker=marker,
                label=ENV_TITLES[env],
            )
        means = part.groupby("phase")["drop"].mean()
        ax.plot(means.index / 1000, 100 * means.to_numpy(), "k_", markersize=20, label="mean")
        ax.axhline(0.0, color="0.5", linewidth=0.8)
        ax.set_xticks(sorted(part["phase"].unique() / 1000))
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    axes[0].set_ylabel("neighbours' mean minus evaluation [points]")
    return save(fig, path)


def analyse(
    runs: dict[str, Sequence[Path]],
    out: Path,
    *,
    depth: float = DEPTH,
    start: int = START,
    figure: bool = True,
    exclude_envs: Iterable[str] = (),
) -> pd.DataFrame:
    """Write ``<out>.md``, ``<out>.csv`` (every evaluation with its phase) and ``<out>.png``.

    Args:
        runs: Per version label, the roots holding its runs (missing roots are skipped).
        out: Path stem of the outputs.
        depth: Dip depth.
        start: First step considered.
        figure: Whether to draw the figure.
        exclude_envs: Cases whose runs are left out (e.g. ``("crossing",)``).

    Returns:
        The evaluations with their phase (:func:`evaluations_with_phase`).
    """
    excluded = set(exclude_envs)
    loaded = {version: load_evaluations(roots, required=False) for version, roots in runs.items()}
    parts = [
        evaluations_with_phase(data[~data["env"].isin(excluded)], version, start, depth)
        for version, data in loaded.items()
    ]
    evals = pd.concat([p for p in parts if not p.empty] or parts[:1], ignore_index=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    evals.to_csv(out.with_suffix(".csv"), index=False)
    out.with_suffix(".md").write_text(
        "# Collision-free dips and the target-network updates\n\n"
        + dips_markdown(evals, depth, start),
        encoding="utf-8",
    )
    if figure:
        plot_dips(evals, out.with_suffix(".png"))
    return evals


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archive", type=Path, default=ARCHIVE_ROOT, help="the 0.1 runs")
    ap.add_argument("--runs", type=Path, nargs="*", default=list(DEFAULT_ROOTS), help="0.2 runs")
    ap.add_argument("--depth", type=float, default=DEPTH)
    ap.add_argument("--start", type=int, default=START)
    ap.add_argument("--out", type=Path, default=RESULTS / "dips")
    args = ap.parse_args(argv)
    evals = analyse(
        {"0.1": [args.archive], "0.2": args.runs}, args.out, depth=args.depth, start=args.start
    )
    n = int(evals["dip"].sum()) if not evals.empty else 0
    print(f"wrote {args.out.with_suffix('.md')}: {n} dips in {len(evals)} evaluations")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
