"""Why does a trained agent still crash? Classify every crash of the evaluation episodes.

Run::

    python experiments/collision_analysis.py MODEL.zip [MODEL.zip ...] --env highway \\
        [--episodes 1000] [--out results/analysis/collisions_highway_agent2-cnn] \\
        [--safety] [--own-sim]

``--safety`` runs the models under the safety layer (docs/safety.md); ``--own-sim`` uses the
``env.sim`` options of each model's ``.hydra/config.yaml`` (the 0.1 observation for the
archived models).

For each crash it records the other vehicle (ahead or behind, its lane and speed), whether a
lane change was in progress, the ego's speed and its last three actions, and sorts it into
one of: *lane change* (the setpoint lane is not the lane the ego's front axle is in, or the
change is not complete yet), *runs into the car ahead*, *hit from behind*. Off-road ends
(a lane change off the road) are listed too, with the lane and setpoint they started from.
Writes ``<out>.csv`` (one row per failed episode) and ``<out>.md`` (the summary).
"""

from __future__ import annotations

import argparse
from collections import defaultdict, deque
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from truck_lanes.agents.policy import load_policy
from truck_lanes.envs.actions import ACTION_NAMES
from truck_lanes.envs.evaluation import EVAL_SEED_BASE, run_episodes
from truck_lanes.envs.policies import Policy
from truck_lanes.envs.safety import SafetyLayer
from truck_lanes.envs.truck_env import make_sim_params
from truck_lanes.sim.core import BatchedSim
from truck_lanes.sim.layout import (
    E_COLL_WITH,
    E_DIST,
    E_LANE,
    E_LC,
    E_SET,
    E_TIME,
    V_DIR,
    V_LANE,
    V_V,
    V_X,
    ego_extent,
)


def analyse(
    model: Path, env: str, n: int, safety: bool = False, own_sim: bool = False
) -> tuple[pd.DataFrame, dict[str, int]]:
    policy: Policy = load_policy(model)
    if safety:
        policy = SafetyLayer(policy)
    sim_opts = None
    if own_sim:
        cfg = yaml.safe_load((model.parent / ".hydra" / "config.yaml").read_text())
        sim_opts = cfg["env"].get("sim") or None
    params = make_sim_params(env, sim_opts)
    names = ACTION_NAMES[policy.agent]
    last: dict[int, deque] = defaultdict(lambda: deque(maxlen=3))
    final: dict[str, BatchedSim] = {}

    def record(sim: BatchedSim, rows: np.ndarray, actions: np.ndarray) -> None:
        final["sim"] = sim
        for r, a in zip(rows, actions, strict=True):
            last[int(r)].append(names[int(a)])

    seeds = EVAL_SEED_BASE + np.arange(n)
    ep = run_episodes(policy, params, seeds, on_decision=record)
    sim = final["sim"]
    rows = []
    for b in np.nonzero(ep.off_road & ~ep.collided)[0]:
        rows.append(
            {
                "model": str(model),
                "seed": int(seeds[b]),
                "kind": "off road",
                "time_s": sim.ego[b, E_TIME],
                "distance_m": sim.ego[b, E_DIST],
                "ego_speed": sim.veh[b, 0, V_V],
                "ego_lane": int(sim.ego[b, E_LANE]),
                "setpoint_lane": int(sim.ego[b, E_SET]),
                "lane_change_in_progress": bool(sim.ego[b, E_LC] != 0.0),
                "last_actions": " ".join(last[int(b)]),
            }
        )
    for b in np.nonzero(ep.collided)[0]:
        j = int(sim.ego[b, E_COLL_WITH])
        rear, front, _, _ = ego_extent(sim.veh, sim.ego, int(b), sim.p)
        dx = sim.veh[b, j, V_X] - 0.5 * (rear + front)
        changing = sim.ego[b, E_LC] != 0.0 or sim.ego[b, E_SET] != sim.ego[b, E_LANE]
        kind = (
            "lane change"
            if changing
            else ("runs into the car ahead" if dx > 0 else "hit from behind")
        )
        rows.append(
            {
                "model": str(model),
                "seed": int(seeds[b]),
                "kind": kind,
                "time_s": sim.ego[b, E_TIME],
                "distance_m": sim.ego[b, E_DIST],
                "ego_speed": sim.veh[b, 0, V_V],
                "other_speed": sim.veh[b, j, V_V],
                "other_ahead": bool(dx > 0),
                "other_dx_m": dx,
                "other_lane": int(sim.veh[b, j, V_LANE]),
                "other_oncoming": bool(sim.veh[b, j, V_DIR] < 0),
                "ego_lane": int(sim.ego[b, E_LANE]),
                "setpoint_lane": int(sim.ego[b, E_SET]),
                "lane_change_in_progress": bool(sim.ego[b, E_LC] != 0.0),
                "last_actions": " ".join(last[int(b)]),
            }
        )
    summary = {
        "episodes": n,
        "crashes": int(ep.collided.sum()),
        "off_road": int((ep.off_road & ~ep.collided).sum()),
    }
    return pd.DataFrame(rows), summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--env", default="highway", choices=["highway", "overtake"])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--safety", action="store_true", help="under the safety layer")
    ap.add_argument(
        "--own-sim", action="store_true", help="the env.sim options of the model's .hydra config"
    )
    args = ap.parse_args()
    frames, lines = [], []
    for model in args.models:
        df, s = analyse(model, args.env, args.episodes, args.safety, args.own_sim)
        frames.append(df)
        lines.append(
            f"- `{model}`: {s['crashes']} crashes and {s['off_road']} off-road ends "
            f"in {s['episodes']} episodes"
        )
    crashes = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    md = [
        "# Failed evaluation episodes of trained agents",
        "",
        "Made by `python experiments/collision_analysis.py "
        + " ".join(map(str, args.models))
        + f" --env {args.env} --episodes {args.episodes}"
        + (" --safety" if args.safety else "")
        + (" --own-sim" if args.own_sim else "")
        + "`.",
        "",
        *lines,
        "",
    ]
    if len(crashes):
        table = crashes.groupby("kind").agg(
            episodes=("seed", "size"),
            ego_speed=("ego_speed", "mean"),
            lane_change_in_progress=("lane_change_in_progress", "mean"),
        )
        md += [
            table.to_markdown(floatfmt=".2f"),
            "",
            "Every failed episode:",
            "",
            crashes.drop(columns=["model"]).to_markdown(index=False, floatfmt=".2f"),
        ]
    text = "\n".join(md) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        crashes.to_csv(args.out.with_suffix(".csv"), index=False)
        args.out.with_suffix(".md").write_text(text)
        print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
