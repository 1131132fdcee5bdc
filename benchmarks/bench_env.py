"""Simulator speed: gymnasium steps/s and the wall time of a 1,000-episode evaluation.

Run::

    python benchmarks/bench_env.py [--steps 200000] [--out results/benchmarks/env.json]

Single process, one thread (numba kernels are single-threaded). The first, compiling call is
excluded from the timings and reported on its own.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import truck_lanes  # noqa: F401
from truck_lanes.envs.evaluation import evaluate, reference_episodes
from truck_lanes.envs.policies import make_policy
from truck_lanes.envs.truck_env import make_sim_params


def env_steps_per_second(env_id: str, agent: str, steps: int, seed: int = 0) -> dict:
    env = gym.make(env_id, agent=agent)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    episodes = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
            episodes += 1
    dt = time.perf_counter() - t0
    return {
        "env": env_id,
        "agent": agent,
        "steps": steps,
        "episodes": episodes,
        "seconds": dt,
        "steps_per_s": steps / dt,
    }


def eval_wall_time(scenario: str, policy: str, n: int) -> dict:
    reference_episodes.cache_clear()
    t0 = time.perf_counter()
    r = evaluate(make_policy(policy, scenario), scenario, n)
    total = time.perf_counter() - t0
    # Second call: v̄_ref cached, so only the policy's own episodes run.
    t1 = time.perf_counter()
    evaluate(make_policy(policy, scenario), scenario, n)
    cached = time.perf_counter() - t1
    return {
        "scenario": scenario,
        "policy": policy,
        "n_episodes": n,
        "seconds_with_reference": total,
        "seconds_reference_cached": cached,
        "collision_free": r.collision_free,
        "performance_index": r.performance_index,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    t0 = time.perf_counter()
    make_sim_params("highway")
    evaluate(make_policy("reference"), "highway", 2)
    env_steps_per_second("TruckHighway-v0", "agent2", 10)
    warmup = time.perf_counter() - t0

    rows = [
        env_steps_per_second(e, a, args.steps)
        for e in ("TruckHighway-v0", "TruckOvertake-v0")
        for a in ("agent1", "agent2")
    ]
    for r in rows:
        print(
            f"{r['env']:18s} {r['agent']}: {r['steps_per_s']:9,.0f} steps/s "
            f"({r['steps']} random steps, {r['episodes']} resets)"
        )
    evals = [
        eval_wall_time(s, p, args.episodes)
        for s in ("highway", "overtake")
        for p in ("reference", "stay")
    ]
    for e in evals:
        print(
            f"evaluate {e['policy']:9s} on {e['scenario']:8s} x{e['n_episodes']}: "
            f"{e['seconds_with_reference']:.2f} s (incl. the reference's own episodes), "
            f"{e['seconds_reference_cached']:.2f} s with v̄_ref cached"
        )
    print(f"(first-call warm-up incl. numba compile or cache load: {warmup:.1f} s)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps(
                {
                    "command": "python benchmarks/bench_env.py "
                    + " ".join(f"--{k} {v}" for k, v in vars(args).items() if v is not None),
                    "machine": platform.processor() or platform.machine(),
                    "python": platform.python_version(),
                    "numpy": np.__version__,
                    "warmup_s": warmup,
                    "env_steps": rows,
                    "evaluation": evals,
                },
                indent=2,
            )
        )
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
