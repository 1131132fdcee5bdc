"""The VecEnv step around TruckHighway-v0: the env alone, SB3's Monitor + DummyVecEnv, and
Monitor + SingleEnvVecEnv. Random actions, resets included; thread CPU time,
best of 5 trials of 3,000 steps.

    python benchmarks/bench_vec_env.py
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import truck_lanes  # noqa: F401
from truck_lanes.agents.vec_env import wrap_single_env


def make() -> gym.Env:
    return gym.make("TruckHighway-v0", agent="agent2")


def main() -> None:
    raw = make()
    raw.reset(seed=0)
    venvs = {"Monitor + DummyVecEnv": DummyVecEnv([lambda: Monitor(make())])}
    venvs["Monitor + SingleEnvVecEnv"] = wrap_single_env(make())
    for v in venvs.values():
        v.seed(0)
        v.reset()
    actions = np.random.default_rng(0).integers(6, size=(3000, 1))
    res: dict[str, list[float]] = {"env alone": [], **{k: [] for k in venvs}}
    for _ in range(5):
        t0 = time.thread_time()
        for a in actions:
            _, _, term, trunc, _ = raw.step(int(a[0]))
            if term or trunc:
                raw.reset()
        res["env alone"].append((time.thread_time() - t0) / len(actions) * 1e6)
        for k, v in venvs.items():
            t0 = time.thread_time()
            for a in actions:
                v.step(a)
            res[k].append((time.thread_time() - t0) / len(actions) * 1e6)
    for k, x in res.items():
        print(f"{k:28s} {min(x):6.1f} µs per step (best of 5)")


if __name__ == "__main__":
    main()
