"""Why does a trained agent still crash? Classify every crash of the evaluation episodes.

Run::

    python -m experiments.collision_analysis MODEL.zip [MODEL.zip ...] --env highway \\
        [--episodes 1000] [--out results/analysis/collisions_highway_agent2-cnn] [--sim-from-run]

For each crash it records the other vehicle (ahead or behind, its lane and speed), whether a
lane change was in progress, the ego's speed and its last three actions, and sorts it into
one of: *lane change* (the setpoint lane is not the lane the ego's front axle is in, or the
change is not complete yet), *runs into the car ahead*, *hit from behind*. Off-road ends
(a lane change off the road) are listed too, with the lane and setpoint they started from.
At the crossing (``--env crossing``) a failed episode is one with a collision, a forced
braking (a priority car braked harder than b_safe for the truck) or a near collision. Each
decision is watched: when the truck's front entered the priority road and, at the decision
that took it in, its speed and the gap it entered, the lag (s) until the next car of each lane
reaches its path at its speed (the reference driver's measure; 0 while a car is in the path);
whether it ever stood (below 0.1 m/s) with its body on the priority road; and when a car first
braked hard for it. Each failed episode falls into the first of :data:`CROSSING_KINDS` that
fits.

Writes ``<out>.csv`` (one row per failed episode) and ``<out>.md`` (the summary; at the
crossing, per kind, its count and its first episodes as examples).
"""

from __future__ import annotations

import argparse
from collections import defaultdict, deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml

from truck_lanes.agents import load_policy
from truck_lanes.envs import (
    ACTION_NAMES,
    EVAL_SEED_BASE,
    SCENARIOS,
    EpisodeStats,
    Policy,
    make_sim_params,
    run_episodes,
)
from truck_lanes.sim import BatchedSim, SimParams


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


CROSSING_KINDS = (
    "stopped in the conflict zone",
    "into a passing car",
    "in front of a near car",
    "car into the trailer",
    "forced braking only",
    "near collision only",
)
"""The crossing's failure kinds, in the order they are tested:

- *stopped in the conflict zone*: a collision after the truck stood with its body on the
  priority road;
- *into a passing car*: the tractor hit a car that was already in the truck's path when the
  truck entered (a lag of 0 in its lane);
- *in front of a near car*: the tractor hit a car that reached the path after the entry;
- *car into the trailer*: a car hit the trailer, the tractor having passed its lane;
- *forced braking only*: no collision, but a car braked harder than b_safe for the truck;
- *near collision only*: no collision, no forced braking, a near collision.
"""
STOPPED = 0.1
"""The truck stands below this speed [m/s] (the baselines' standing time)."""


def _replay(
    policy: Policy,
    env: str,
    n: int,
    sim: dict[str, Any] | None,
    watch: Callable[[BatchedSim, np.ndarray], None] | None = None,
) -> tuple[EpisodeStats, BatchedSim, np.ndarray, dict[int, deque]]:
    """Run the ``n`` evaluation episodes; returns their stats, the final state, the seeds and
    each episode's last three actions. ``watch(sim, rows)`` sees every decision first."""
    params = make_sim_params(env, sim)
    names = ACTION_NAMES[policy.agent]
    last: dict[int, deque] = defaultdict(lambda: deque(maxlen=3))
    final: dict[str, BatchedSim] = {}

    def record(sim: BatchedSim, rows: np.ndarray, actions: np.ndarray) -> None:
        final["sim"] = sim
        if watch is not None:
            watch(sim, rows)
        for r, a in zip(rows, actions, strict=True):
            last[int(r)].append(names[int(a)])

    seeds = EVAL_SEED_BASE + np.arange(n)
    ep = run_episodes(policy, params, seeds, on_decision=record)
    return ep, final["sim"], seeds, last


def _lane_rows(policy: Policy, env: str, n: int, sim: dict[str, Any] | None) -> list[dict]:
    """The highway's and the overtaking case's failed episodes (the module doc's kinds)."""
    ep, sim_state, seeds, last = _replay(policy, env, n, sim)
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
    return rows


class CrossingWatch:
    """What each decision of a batch of crossing episodes shows (module doc).

    Args:
        n: Episodes in the batch.
        params: Their simulation parameters.
    """

    def __init__(self, n: int, params: SimParams) -> None:
        self.params = params
        self.entry_time = np.full(n, np.nan)
        """Time of the decision that took the front onto the priority road [s]."""
        self.entry_speed = np.full(n, np.nan)
        """[m/s]"""
        self.entry_gap = np.full((n, 2), np.nan)
        """Per lane (0 near, its cars from the left; 1 far), the lag at that decision [s]."""
        self.stopped_at = np.full(n, np.nan)
        """First time the truck stood with its body on the priority road [s]."""
        self.first_forced = np.full(n, np.nan)
        """End of the first interval with a forced braking [s]."""
        self.on_road = np.zeros(n, dtype=bool)
        """Whether the front has reached the priority road."""
        self._forced = np.zeros(n)

    def lags(self, obs: np.ndarray) -> np.ndarray:
        """Per row and lane, the time until the next car reaches the truck's path [s].

        From the observation (the cars' distances to the conflict point, speeds and
        directions), as the reference driver measures it: 0 while a car is in the path,
        infinite when none approaches.
        """
        p = self.params
        reach = 0.5 * p.car.length + 0.5 * p.truck.width
        ds = obs[:, 3::3].astype(float) * p.obs_range
        v = obs[:, 4::3].astype(float) * p.obs_speed
        direction = obs[:, 5::3]
        coming = (direction != 0.0) & (ds > -reach)
        lag = np.where(coming, np.maximum(ds - reach, 0.0) / np.maximum(v, 0.1), np.inf)
        return np.stack(
            [np.where(direction == d, lag, np.inf).min(axis=1) for d in (-1.0, 1.0)], axis=1
        )

    def __call__(self, sim: BatchedSim, rows: np.ndarray) -> None:
        p = self.params
        obs = sim.observe(rows)
        now = sim.outcomes()
        t, v = now["time"][rows], sim.ego_speeds(rows)
        to_road, to_clear = obs[:, 1] * p.obs_range, obs[:, 2] * p.obs_range
        before = to_road > 0.0
        # Overwritten until the front is on the road: the last is the decision that entered.
        b = rows[before]
        self.entry_time[b], self.entry_speed[b] = t[before], v[before]
        self.entry_gap[b] = self.lags(obs[before])
        self.on_road[rows[~before]] = True
        standing = (to_road < 0.0) & (to_clear > 0.0) & (v < STOPPED)
        fresh = rows[standing & np.isnan(self.stopped_at[rows])]
        self.stopped_at[fresh] = now["time"][fresh]
        forced = now["forced_braking"][rows] > self._forced[rows]
        fresh = rows[forced & np.isnan(self.first_forced[rows])]
        self.first_forced[fresh] = now["time"][fresh]
        self._forced[rows] = now["forced_braking"][rows]


def _crossing_rows(policy: Policy, n: int, sim: dict[str, Any] | None) -> list[dict]:
    """The crossing's failed episodes, each of one of :data:`CROSSING_KINDS`."""
    params = make_sim_params("crossing", sim)
    watch = CrossingWatch(n, params)
    ep, sim_state, seeds, last = _replay(policy, "crossing", n, sim, watch)
    watch(sim_state, np.arange(n))  # the end state: a stop or a forced braking in the last step
    # An episode that ends before the road has no entry.
    watch.entry_time[~watch.on_road] = np.nan
    watch.entry_speed[~watch.on_road] = np.nan
    watch.entry_gap[~watch.on_road] = np.nan
    end = sim_state.outcomes()
    assert ep.forced_braking is not None
    failed = ep.collided | (ep.forced_braking > 0) | (ep.near_collisions > 0)
    rows = []
    for b in np.nonzero(failed)[0]:
        b = int(b)
        st = sim_state.status(b)
        row: dict[str, Any] = {
            "seed": int(seeds[b]),
            "time_s": st.time,
            "distance_m": st.distance,
            "ego_speed": st.speed,
            "entered": bool(watch.on_road[b]),
            "entry_time_s": watch.entry_time[b],
            "entry_speed": watch.entry_speed[b],
            "entry_gap_s": float(np.min(watch.entry_gap[b])),
            "entry_gap_near_s": watch.entry_gap[b, 0],
            "entry_gap_far_s": watch.entry_gap[b, 1],
            "stopped_in_zone_s": watch.stopped_at[b],
            "forced_braking": int(end["forced_braking"][b]),
            "first_forced_braking_s": watch.first_forced[b],
            "near_collisions": int(ep.near_collisions[b]),
            "collided": bool(st.collided),
        }
        if st.collided:
            other = sim_state.vehicle(b, st.collided_with)
            lane = 0 if other.oncoming else 1  # lane 0 carries the cars towards -y
            tractor = sim_state.scene(b).boxes[0]
            half = 0.5 * params.car.width
            hit = "tractor" if other.x + half > tractor[0] - tractor[3] else "trailer"
            if not np.isnan(watch.stopped_at[b]):
                kind = CROSSING_KINDS[0]
            elif hit == "tractor":
                kind = CROSSING_KINDS[1] if watch.entry_gap[b, lane] == 0.0 else CROSSING_KINDS[2]
            else:
                kind = CROSSING_KINDS[3]
            row.update(
                kind=kind,
                hit_body=hit,
                other_lane="near" if lane == 0 else "far",
                other_speed=other.speed,
                other_gap_at_entry_s=watch.entry_gap[b, lane],
            )
        else:
            row["kind"] = CROSSING_KINDS[4] if row["forced_braking"] else CROSSING_KINDS[5]
        row["last_actions"] = " ".join(last[b])
        rows.append(row)
    return rows


def analyse(
    model: Path, env: str, n: int, sim: dict[str, Any] | None = None
) -> tuple[pd.DataFrame, dict[str, int]]:
    """Replay ``n`` evaluation episodes of ``model`` and describe each failed one.

    Args:
        model: A saved model.
        env: ``"highway"``, ``"overtake"`` or ``"crossing"``.
        n: Evaluation episodes (the harness's fixed seeds).
        sim: ``env.sim`` overrides, e.g. :func:`run_sim_options` of the model's run.

    Returns:
        One row per failed episode, and the counts of episodes, crashes and off-road ends
        (at the crossing also of the episodes with a forced braking but no collision).
    """
    policy = load_policy(model)
    rows = _crossing_rows(policy, n, sim) if env == "crossing" else _lane_rows(policy, env, n, sim)
    df = pd.DataFrame([{"model": str(model), **r} for r in rows])
    kinds = df["kind"] if len(df) else pd.Series(dtype=str)
    off_road = int(kinds.eq("off road").sum())
    summary = {"episodes": n, "off_road": off_road}
    if env == "crossing":
        summary["crashes"] = int(df["collided"].sum()) if len(df) else 0
        summary["forced_braking_only"] = int(kinds.eq(CROSSING_KINDS[4]).sum())
        summary["near_collision_only"] = int(kinds.eq(CROSSING_KINDS[5]).sum())
    else:
        summary["crashes"] = len(df) - off_road
    return df, summary


EXAMPLES = 2
"""Example episodes per kind in a crossing analysis's markdown."""


def _crossing_markdown(failed: pd.DataFrame) -> list[str]:
    """Per kind its count and means, then its first :data:`EXAMPLES` episodes."""
    order = [k for k in CROSSING_KINDS if k in set(failed["kind"])]
    table = (
        failed.groupby("kind")
        .agg(
            episodes=("seed", "size"),
            time_s=("time_s", "mean"),
            entry_speed=("entry_speed", "mean"),
            entry_gap_s=("entry_gap_s", "median"),
            forced_braking=("forced_braking", "mean"),
        )
        .reindex(order)
    )
    cols = ["seed", "kind", "time_s", "entry_time_s", "entry_speed", "entry_gap_near_s"]
    cols += ["entry_gap_far_s", "first_forced_braking_s", "last_actions"]
    cols += [c for c in ("hit_body", "other_lane", "other_speed") if c in failed]
    examples = pd.concat(
        [failed[failed["kind"] == k].sort_values("seed").head(EXAMPLES) for k in order]
    )[cols]
    return [
        "Per kind (experiments/collision_analysis.py, CROSSING_KINDS): its episodes, their mean "
        "end time [s] and entry speed [m/s], the median gap the truck entered [s] (the lag "
        "to the next car of either lane at the decision that took its front onto the priority "
        "road; the reference accepts 7.5 s) and the mean forced brakings per episode.",
        "",
        table.to_markdown(floatfmt=".2f"),
        "",
        f"The first {EXAMPLES} episodes of each kind (every one is in the csv; gaps per lane, "
        "near = the cars from the left):",
        "",
        examples.to_markdown(index=False, floatfmt=".2f"),
    ]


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
        ends = (
            f"{s['forced_braking_only']} more with a forced braking and "
            f"{s['near_collision_only']} with a near collision only"
            if env == "crossing"
            else f"{s['off_road']} off-road ends"
        )
        lines.append(f"- `{model}`: {s['crashes']} crashes and {ends} in {s['episodes']} episodes")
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
    if len(crashes) and env == "crossing":
        md += _crossing_markdown(crashes)
    elif len(crashes):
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
