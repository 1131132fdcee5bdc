"""Sanity of the simulated world: scripted drivers over the 1,000 evaluation seeds.

Run::

    python -m experiments.sanity_world [--episodes 1000] [--out results/sanity_world]

Writes ``<out>.csv`` and ``<out>.md``. The reference must be (nearly) collision-free and
score exactly 1 against itself; "stay" is safe but slower; "random" collides.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from truck_lanes.envs import evaluate, make_policy

CASES = [("reference", None), ("stay", None), ("random", "agent1"), ("random", "agent2")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("results/sanity_world"))
    args = ap.parse_args()
    rows = []
    for scenario in ("highway", "overtake"):
        for name, agent in CASES:
            r = evaluate(make_policy(name, scenario, agent), scenario, args.episodes)
            ep = r.episodes
            rows.append(
                {
                    "scenario": scenario,
                    "policy": r.policy,
                    "episodes": r.n_episodes,
                    "collision_free_%": 100 * r.collision_free,
                    "collisions_%": 100 * float(np.mean(ep.collided)),
                    "off_road_%": 100 * float(np.mean(ep.off_road)),
                    "performance_index": r.performance_index,
                    "pi_exactly_1_%": 100 * float(np.mean(r.pi == 1.0)),
                    "mean_speed_m/s": r.mean_speed,
                    "near_collisions_per_episode": r.near_collisions,
                    "lane_change_share_%": 100
                    * sum(v for k, v in r.action_shares.items() if k in ("left", "right")),
                    "reference_collision_free_%": 100 * r.reference_collision_free,
                    "rejections_per_episode": float(np.mean(ep.rejections)),
                    "wall_s": r.wall_time,
                }
            )
            print(r.table())
    df = pd.DataFrame(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(args.out.with_suffix(".csv"), index=False)
    cmd = f"python -m experiments.sanity_world --episodes {args.episodes} --out {args.out}"
    md = [
        f"# Sanity of the simulated world\n\nMade by `{cmd}`.\n",
        df.drop(columns=["wall_s"]).to_markdown(index=False, floatfmt=".3f"),
    ]
    args.out.with_suffix(".md").write_text("\n".join(md) + "\n")
    print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
