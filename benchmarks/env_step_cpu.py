"""Wall and CPU time of 20,000 random env steps in one fresh process, after 3,000 warm-up steps.

A minimal check without ``bench_env.py``'s machinery, to compare trees directly::

    cd <tree> && PYTHONPATH=<tree> python /path/to/benchmarks/env_step_cpu.py [env_id] [agent]
"""

from __future__ import annotations

import sys
import time

import gymnasium as gym

import truck_lanes


def main() -> None:
    env_id = sys.argv[1] if len(sys.argv) > 1 else "TruckHighway-v0"
    agent = sys.argv[2] if len(sys.argv) > 2 else "agent2"
    env = gym.make(env_id, agent=agent)
    env.action_space.seed(0)
    env.reset(seed=0)

    def steps(n: int) -> None:
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()

    steps(3000)
    t, c = time.perf_counter(), time.process_time()
    steps(20000)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    print(f"{truck_lanes.__file__}: {env_id} {agent}: wall {wall:.2f} s, process CPU {cpu:.2f} s")


if __name__ == "__main__":
    main()
