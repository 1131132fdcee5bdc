"""Why does a trained agent still crash? Classify every crash of the evaluation episodes.

Run::

    python -m experiments.collision_analysis MODEL.zip [MODEL.zip ...] --env highway \\
        [--episodes 1000] [--out results/analysis/collisions_highway_agent2-cnn] [--sim-from-run]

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
from typing import Any

import numpy as np
import pandas as pd
import yaml

from truck_lanes.agents import load_policy
from truck_lanes.envs import ACTION_NAMES, EVAL_SEED_BASE, SCENARIOS, make_sim_params, run_episodes
from truck_lanes.sim import BatchedSim


def run_sim_options(run_dir: Path) -> dict[str, Any]:
    """The ``env.sim`` options a run was trained with (``{}`` when its config has none).

    An archived 0.1 run names the 0.1 observation there, so its model is replayed with the
    observation it learned from.
    """
    path = Path(run_dir) / ".hydra" / "config.yaml"
    cfg = yaml.safe_load(path.read_text(encoding="utf-8")) if path.is_file() else None
    env = cfg.get("env") if isinstance(cfg, dict) else None
    sim = env.get("sim") if isinstance(env, dict) else None
    return dict(sim) if isinstance(sim, dict) else {}


def analyse(
    model: Path, env: str, n: int, sim: dict[str, Any] | None = None
) -> tuple[pd.DataFrame, dict[str, int]]:
    """Replay ``n`` evaluation episodes of ``model`` and describe each failed one.

    Args:
        model: A saved model.
        env: ``"highway"`` or ``"overtake"``.
        n: Evaluation episodes (the harness's fixed seeds).
        sim: ``env.sim`` overrides, e.g. :func:`run_sim_options` of the model's run.

    Returns:
        One row per failed episode, and the counts of episodes, crashes and off-road ends.
    """
    policy = load_policy(model)
    params = make_sim_params(env, sim)
    names = ACTION_NAMES[policy.agent]
    last: dict[int, deque] = defaultdict(lambda: deque(maxlen=3))
    final: dict[str, BatchedSim] = {}

    def record(sim: BatchedSim, rows: np.ndarray, actions: np.ndarray) -> None:
        final["sim"] = sim
        for r, a in zip(rows, actions, strict=True):
            last[int(r)].append(names[int(a)])

    seeds = EVAL_SEED_BASE + np.arange(n)
    ep = run_episodes(policy, params, seeds, on_decision=record)
    sim_state = final["sim"]
    rows = []

    def ego_columns(b: int) -> dict[str, Any]:
        st = sim_state.status(b)
        return {
            "time_s": st.time,
            "distance_m": st.distance,
            "ego_speed": st.speed,
        }

    for b in np.nonzero(ep.off_road & ~ep.collided)[0]:
        st = sim_state.status(int(b))
        rows.append(
            {
                "model": str(model),
                "seed": int(seeds[b]),
                "kind": "off road",
                **ego_columns(int(b)),
                "ego_lane": st.lane,
                "setpoint_lane": st.setpoint_lane,
                "lane_change_in_progress": st.changing_lane,
                "last_actions": " ".join(last[int(b)]),
            }
        )
    for b in np.nonzero(ep.collided)[0]:
        st = sim_state.status(int(b))
        other = sim_state.vehicle(int(b), st.collided_with)
        dx = other.x - sim_state.ego_centre(int(b))
        changing = st.changing_lane or st.setpoint_lane != st.lane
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
                **ego_columns(int(b)),
                "other_speed": other.speed,
                "other_ahead": bool(dx > 0),
                "other_dx_m": dx,
                "other_lane": other.lane,
                "other_oncoming": other.oncoming,
                "ego_lane": st.lane,
                "setpoint_lane": st.setpoint_lane,
                "lane_change_in_progress": st.changing_lane,
                "last_actions": " ".join(last[int(b)]),
            }
        )
    summary = {
        "episodes": n,
        "crashes": int(ep.collided.sum()),
        "off_road": int((ep.off_road & ~ep.collided).sum()),
    }
    return pd.DataFrame(rows), summary


def write_analysis(
    models: list[Path],
    env: str,
    episodes: int,
    out: Path | None,
    sim: dict[str, Any] | None = None,
    command: str | None = None,
) -> str:
    """Analyse ``models`` and write ``<out>.csv`` and ``<out>.md`` (when ``out`` is given).

    Returns:
        The markdown summary.
    """
    frames, lines = [], []
    for model in models:
        df, s = analyse(model, env, episodes, sim)
        frames.append(df)
        lines.append(
            f"- `{model}`: {s['crashes']} crashes and {s['off_road']} off-road ends "
            f"in {s['episodes']} episodes"
        )
    crashes = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    if command is None:
        command = (
            "python -m experiments.collision_analysis "
            + " ".join(map(str, models))
            + f" --env {env} --episodes {episodes}"
            + (" --sim-from-run" if sim else "")
        )
    md = ["# Failed evaluation episodes of trained agents", "", f"Made by `{command}`.", ""]
    if sim:
        md += [f"Observation options of the run: `{sim}`.", ""]
    md += [*lines, ""]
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
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        crashes.to_csv(out.with_suffix(".csv"), index=False)
        out.with_suffix(".md").write_text(text)
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--env", default="highway", choices=list(SCENARIOS))
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--sim-from-run",
        action="store_true",
        help="replay with the env.sim options of the first model's run (.hydra/config.yaml)",
    )
    args = ap.parse_args()
    sim = run_sim_options(args.models[0].parent) if args.sim_from_run else None
    text = write_analysis(args.models, args.env, args.episodes, args.out, sim)
    print(text)
    if args.out:
        print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
