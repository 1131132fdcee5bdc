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
- **rear-end** (runs into the car ahead) and **hit from behind**.

Usage::

    python experiments/failure_summary.py [results/analysis] [--out results/analysis/summary.md]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pandas as pd

PATTERNS = (
    "off road, repeated press",
    "off road, other",
    "oncoming, returning",
    "oncoming, other",
    "lane change",
    "rear-end",
    "hit from behind",
)
_NAME = re.compile(r"failures_(?P<env>[a-z]+)_(?P<variant>[a-z0-9]+-[a-z]+)_seed(?P<seed>\d+)\.csv")
_OWN_LANE = 0
"""The truck's own (right) lane in the overtaking case."""


def pattern(row: pd.Series) -> str:
    """The pattern of one failed episode (see the module doc)."""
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


def to_markdown(df: pd.DataFrame, command: str) -> str:
    """The table per env, with a total row per variant, of 1,000 episodes per model."""
    lines = [
        "# Failed evaluation episodes of the final models, by pattern",
        "",
        f"Made by `{command}` from the `failures_*.csv` files of",
        "`experiments/collision_analysis.py` (1,000 evaluation episodes per model; the",
        "patterns are defined in `experiments/failure_summary.py`).",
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", type=Path, default=Path("results/analysis"))
    ap.add_argument("--out", type=Path, default=None, help="write the markdown table here")
    args = ap.parse_args()
    df = summarise(args.folder)
    command = (
        "python experiments/failure_summary.py "
        + str(args.folder)
        + (f" --out {args.out}" if args.out else "")
    )
    text = to_markdown(df, command)
    if args.out:
        args.out.write_text(text)
        df.to_csv(args.out.with_suffix(".csv"), index=False)
        print(f"wrote {args.out} and {args.out.with_suffix('.csv')}")
    print(text)


if __name__ == "__main__":
    main()
