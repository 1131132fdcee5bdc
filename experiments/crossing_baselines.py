"""The crossing's reference, baselines and critical gaps on the evaluation episodes.

Run (from the repository root)::

    python -m experiments.crossing_baselines [--episodes 1000] [--out results/crossing/baselines]

Evaluates on TruckCrossing-v0's fixed evaluation seeds: the reference (IDM to the stop line,
then the HCM's heavy-vehicle critical gap of 7.5 s), the same driver with other critical gaps
(6.5 s is the HCM's base value, a passenger car's), ``stay`` (wait for an empty road), the
scripted observation-only driver, the oracle planner (``CrossingPlanner``) and ``random``.
p̃ is against the reference throughout; ``return`` is the mean discounted return of the env's
reward with the training's γ = 0.99 (:mod:`experiments.crossing_returns`).
Writes ``<out>.csv`` and ``<out>.md`` (docs/environments.md, "TruckCrossing-v0").
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from experiments.crossing_returns import GAMMA, discounted_returns
from truck_lanes.envs import (
    EVAL_SEED_BASE,
    CrossingPlanner,
    CrossingScriptedDriver,
    GapAcceptanceDriver,
    GapAcceptanceParams,
    Policy,
    evaluate,
    make_policy,
    make_sim_params,
    run_episodes,
)
from truck_lanes.sim import BatchedSim

CRITICAL_GAPS = (4.5, 5.5, 6.5, 8.5)
"""[s]: other critical gaps than the reference's 7.5 s; 6.5 s is the HCM's passenger car."""


def drivers() -> list[tuple[Policy, str]]:
    """Every driver of the table, with a note on each."""
    out: list[tuple[Policy, str]] = [
        (make_policy("reference", "crossing"), "reference: HCM heavy-vehicle critical gap 7.5 s"),
    ]
    for t_c in CRITICAL_GAPS:
        note = "HCM base (passenger car)" if t_c == 6.5 else "critical gap varied"
        out.append((GapAcceptanceDriver(GapAcceptanceParams(critical_gap=t_c)), note))
    out += [
        (make_policy("stay", "crossing"), "wait for an empty road (250 m)"),
        (CrossingScriptedDriver(), "scripted, observation only"),
        (CrossingPlanner(), "oracle planner (future trajectories known)"),
        (make_policy("random", "crossing"), "uniform over the 4 actions"),
    ]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("results/crossing/baselines"))
    args = ap.parse_args()
    rows = []
    t0 = time.perf_counter()
    params = make_sim_params("crossing")
    seeds = EVAL_SEED_BASE + np.arange(args.episodes)
    # Fresh instances of each driver replay the same episodes (every driver is deterministic,
    # random included: its generator is seeded) to count the standing time and the return.
    for (policy, note), (replay, _), (again_, _) in zip(
        drivers(), drivers(), drivers(), strict=True
    ):
        r = evaluate(policy, "crossing", args.episodes)
        ep = r.episodes
        standing = np.zeros(args.episodes)

        def count(
            sim: BatchedSim, rows_: np.ndarray, actions: np.ndarray, standing: np.ndarray = standing
        ) -> None:
            standing[rows_] += sim.ego_speeds(rows_) < 0.1

        again = run_episodes(replay, params, seeds, on_decision=count)
        assert np.array_equal(again.distance, ep.distance), "the replay differs"
        returns = discounted_returns(again_, "crossing", seeds, GAMMA)
        t_ep = ep.distance / np.maximum(ep.mean_speed, 1e-9)
        rows.append(
            {
                "policy": policy.name,
                "note": note,
                "collision_free_%": 100.0 * r.collision_free,
                "collisions": int(ep.collided.sum()),
                "performance_index": r.performance_index,
                "mean_speed_m/s": r.mean_speed,
                "mean_time_s": float(np.mean(t_ep)),
                "max_time_s": float(np.max(t_ep)),
                "standing_s": float(np.mean(standing)),
                "standing_over_5s_%": 100.0 * float(np.mean(standing > 5)),
                "near_collisions_per_episode": r.near_collisions,
                "forced_braking_per_episode": r.forced_braking,
                "return": float(np.mean(returns.total)),
                "rejections": int(ep.rejections.sum()),
            }
        )
        print(f"{policy.name}: {r.collision_free:.3f} collision-free, p̃ {r.performance_index:.3f}")
    wall = time.perf_counter() - t0
    df = pd.DataFrame(rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(args.out.with_suffix(".csv"), index=False)
    md = [
        "# TruckCrossing-v0: reference, baselines and critical gaps",
        "",
        f"Made by `python -m experiments.crossing_baselines --episodes {args.episodes} "
        f"--out {args.out}` ({wall:.0f} s). {args.episodes} evaluation episodes per row, the "
        "same seeds for every row; p̃ against the reference. Forced braking: decisions in "
        "which a priority car braked harder than b_safe = 4 m/s² because of the truck, per "
        "episode. Standing: decisions that ended with the truck below 0.1 m/s, per episode "
        "(mean), and the share of episodes with more than 5. Return: the mean discounted return "
        "of the env's reward, γ = 0.99 (experiments/crossing_returns.py). Rejections: initial "
        "states redrawn by the rejection rule, in all episodes. docs/environments.md, "
        '"TruckCrossing-v0", describes the drivers.',
        "",
        df.to_markdown(index=False, floatfmt=".3f"),
        "",
    ]
    args.out.with_suffix(".md").write_text("\n".join(md))
    print(f"wrote {args.out}.csv and {args.out}.md")


if __name__ == "__main__":
    main()
