"""One table of the failed evaluation episodes of every analysed final model.

Reads the ``failures_<env>_<variant>_seed<k>.csv`` files that ``collision_analysis.py``
writes and counts, per model, its failures by pattern:

- **off road, repeated press**: the episode ends off the road after the same lane-change
  action twice or more in a row (the observation trap of docs/results.md);
- **off road, other**;
- **oncoming, returning**: a collision with an oncoming car while the truck changes back to
  its own (right) lane, lane 0;
- **oncoming, other**: any other collision with an oncoming car;
- **lane change**: a collision with a same-direction car during a lane change;
- **rear-end** (runs into the car ahead) and **hit from behind**;
- at the crossing, the kinds of ``collision_analysis.CROSSING_KINDS`` (stopped in the
  conflict zone, into a passing car, in front of a near car, car into the trailer, forced
  braking only, near collision only).

For the "oncoming, returning" crashes it adds their timing: the closing speed, and how long
an oncoming car at that speed takes from the observation's horizon to the truck. The horizon
is the overtaking scenario's Δs_max (1,000 m since envs 0.2; ``--obs-distance 200`` for the
analyses of the 0.1 archive).

Usage::

    python -m experiments.failure_summary [results/analysis] [--out results/analysis/summary.md]
        [--obs-distance M]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pandas as pd

from experiments.collision_analysis import CROSSING_KINDS
from truck_lanes.envs import make_sim_params

LANE_PATTERNS = (
    "off road, repeated press",
    "off road, other",
    "oncoming, returning",
    "oncoming, other",
    "lane change",
    "rear-end",
    "hit from behind",
)
"""The highway's and the overtaking case's patterns."""
PATTERNS = LANE_PATTERNS + CROSSING_KINDS
_NAME = re.compile(r"failures_(?P<env>[a-z]+)_(?P<variant>[a-z0-9]+-[a-z]+)_seed(?P<seed>\d+)\.csv")
_OWN_LANE = 0
"""The truck's own (right) lane in the overtaking case."""


def pattern(row: pd.Series) -> str:
    """The pattern of one failed episode (see the module doc)."""
    if row["kind"] in CROSSING_KINDS:
        return str(row["kind"])
    actions = str(row.get("last_actions", "")).split()
    if row["kind"] == "off road":
        repeated = (
            len(actions) >= 2 and actions[-1] in ("left", "right") and actions[-2] == actions[-1]
        )
        return "off road, repeated press" if repeated else "off road, other"
    if bool(row.get("other_oncoming", False)):
        returning = row["kind"] == "lane change" and int(row["setpoint_lane"]) == _OWN_LANE
        return "oncoming, returning" if returning else "oncoming, other"
    if row["kind"] == "lane change":
        return "lane change"
    return "rear-end" if row["kind"] == "runs into the car ahead" else "hit from behind"


def summarise(folder: Path) -> pd.DataFrame:
    """One row per analysed model: env, variant, seed, failures, then a count per pattern."""
    rows = []
    for path in sorted(folder.glob("failures_*.csv")):
        m = _NAME.fullmatch(path.name)
        if m is None:
            continue
        try:
            d = pd.read_csv(path)
        except pd.errors.EmptyDataError:  # a model with no failed episode
            d = pd.DataFrame(columns=["kind"])
        counts = d.apply(pattern, axis=1).value_counts() if len(d) else pd.Series(dtype=int)
        rows.append(
            {
                "env": m["env"],
                "variant": m["variant"],
                "seed": int(m["seed"]),
                "failed": len(d),
                **{p: int(counts.get(p, 0)) for p in PATTERNS},
            }
        )
    if not rows:
        raise SystemExit(f"no failures_<env>_<variant>_seed<k>.csv files in {folder}")
    return pd.DataFrame(rows).sort_values(["env", "variant", "seed"]).reset_index(drop=True)


def load_failures(folder: Path) -> pd.DataFrame:
    """Every failed episode of every analysed model, with its env, variant, seed and pattern."""
    parts = []
    for path in sorted(folder.glob("failures_*.csv")):
        m = _NAME.fullmatch(path.name)
        if m is None or not path.read_text().strip():
            continue
        d = pd.read_csv(path)
        d["env"], d["variant"], d["seed"] = m["env"], m["variant"], int(m["seed"])
        d["pattern"] = d.apply(pattern, axis=1)
        parts.append(d)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def returning_crashes(failures: pd.DataFrame, horizon_m: float) -> dict[str, float] | None:
    """Timing of the "oncoming, returning" crashes.

    Args:
        failures: :func:`load_failures`.
        horizon_m: Δs_max of the observation [m]: an oncoming car farther away is shown at
            the clipped distance 1.

    Returns:
        None without such crashes; else their number, the median and range of the closing
        speed (ego speed + oncoming speed at the crash) [m/s], the median and range of the
        time an oncoming car at that closing speed takes from the horizon to the truck [s],
        the number whose second-to-last decision was "right" (the return started 1–2 s
        before the crash) and the number with the front axle back in the own lane.
    """
    if failures.empty:
        return None
    r = failures[failures["pattern"] == "oncoming, returning"]
    if r.empty:
        return None
    closing = r["ego_speed"] + r["other_speed"]
    warning = horizon_m / closing
    actions = r["last_actions"].astype(str).str.split()
    return {
        "n": len(r),
        "closing_median": float(closing.median()),
        "closing_min": float(closing.min()),
        "closing_max": float(closing.max()),
        "warning_median": float(warning.median()),
        "warning_min": float(warning.min()),
        "warning_max": float(warning.max()),
        "right_second_to_last": int((actions.str[-2] == "right").sum()),
        "front_axle_in_own_lane": int((r["ego_lane"] == _OWN_LANE).sum()),
    }


def returning_markdown(stats: dict[str, float] | None, horizon_m: float) -> str:
    """A paragraph on :func:`returning_crashes` ("" without such crashes)."""
    if stats is None:
        return ""
    return (
        "\n## Timing of the crashes while returning (overtaking)\n\n"
        f"{stats['n']:.0f} crashes with an oncoming car while returning to the own lane. "
        f"Closing speed at the crash: median {stats['closing_median']:.1f} m/s "
        f"(range {stats['closing_min']:.1f}–{stats['closing_max']:.1f}). At that speed an "
        f"oncoming car needs {stats['warning_median']:.1f} s (median; range "
        f"{stats['warning_min']:.1f}–{stats['warning_max']:.1f}) from the observation's horizon "
        f"(Δs_max = {horizon_m:.0f} m; farther cars are clipped to it) to the truck. In "
        f"{stats['right_second_to_last']:.0f} of them the second-to-last decision was "
        '"right": the return began 1–2 s before the crash. The front axle was back in the '
        f"own lane in {stats['front_axle_in_own_lane']:.0f}.\n"
    )


def to_markdown(df: pd.DataFrame, command: str) -> str:
    """The table per env, with a total row per variant, of 1,000 episodes per model."""
    lines = [
        "# Failed evaluation episodes of the final models, by pattern",
        "",
        f"Made by `{command}` from the `failures_*.csv` files of",
        "`experiments/collision_analysis.py` (1,000 evaluation episodes per model; the",
        "patterns are defined in `experiments/failure_summary.py`).",
    ]
    if (df["env"] == "crossing").any():
        lines += [
            "At the crossing an episode without a collision fails too when a car braked",
            "harder than b_safe for the truck (forced braking) or came near it.",
        ]
    for env, part in df.groupby("env", sort=True):
        cols = ["failed", *[p for p in PATTERNS if part[p].sum() > 0]]
        lines += ["", f"## {env}", ""]
        lines.append("| variant | seed | " + " | ".join(cols) + " |")
        lines.append("|---|---|" + "---|" * len(cols))
        for variant, rows in part.groupby("variant", sort=True):
            for _, r in rows.iterrows():
                lines.append(
                    f"| {variant} | {r['seed']} | " + " | ".join(str(r[c]) for c in cols) + " |"
                )
            total = rows[cols].sum()
            lines.append(
                f"| **{variant}, all {len(rows)} seeds** | | "
                + " | ".join(f"**{total[c]}**" for c in cols)
                + " |"
            )
    return "\n".join(lines) + "\n"


def overtaking_horizon(obs_distance: float | None = None) -> float:
    """Δs_max of the overtaking observation [m]: ``obs_distance``, else the scenario default."""
    return make_sim_params("overtake", {"obs_distance": obs_distance}).obs_range


def summary_markdown(folder: Path, command: str, obs_distance: float | None = None) -> str:
    """The pattern table of ``folder`` and the timing of the returning crashes."""
    df = summarise(folder)
    horizon = overtaking_horizon(obs_distance)
    return to_markdown(df, command) + returning_markdown(
        returning_crashes(load_failures(folder), horizon), horizon
    )


def write_summary(folder: Path, out: Path, obs_distance: float | None = None) -> Path:
    """Write ``out`` (markdown) and ``out`` with ``.csv`` (the counts); returns ``out``."""
    command = f"python -m experiments.failure_summary {folder} --out {out}" + (
        f" --obs-distance {obs_distance:g}" if obs_distance is not None else ""
    )
    out.write_text(summary_markdown(folder, command, obs_distance))
    summarise(folder).to_csv(out.with_suffix(".csv"), index=False)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", type=Path, default=Path("results/analysis"))
    ap.add_argument("--out", type=Path, default=None, help="write the markdown table here")
    ap.add_argument(
        "--obs-distance",
        type=float,
        default=None,
        help="Δs_max of the analysed models' overtaking observation [m] (default: the "
        "scenario's, 1,000 m; 200 for the 0.1 archive)",
    )
    args = ap.parse_args()
    if args.out:
        write_summary(args.folder, args.out, args.obs_distance)
        print(f"wrote {args.out} and {args.out.with_suffix('.csv')}")
        print(args.out.read_text())
    else:
        command = f"python -m experiments.failure_summary {args.folder}"
        print(summary_markdown(args.folder, command, args.obs_distance))


if __name__ == "__main__":
    main()
