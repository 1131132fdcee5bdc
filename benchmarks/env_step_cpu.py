"""Wall and CPU time of 20,000 random env steps in one fresh process, after 3,000 warm-up steps.

``bench_env.py``'s env-step timing, with the process CPU time beside it, in a process of its
own, to compare trees directly::

    cd <tree> && PYTHONPATH=<tree> python /path/to/benchmarks/env_step_cpu.py [env_id] [agent]
"""

from __future__ import annotations

import sys
import time

from bench_env import env_steps_per_second  # the sibling script

import truck_lanes


def main() -> None:
    env_id = sys.argv[1] if len(sys.argv) > 1 else "TruckHighway-v0"
    agent = sys.argv[2] if len(sys.argv) > 2 else "agent2"
    env_steps_per_second(env_id, agent, 3000)  # warm-up: numba cache load, first calls
    c = time.process_time()
    wall = env_steps_per_second(env_id, agent, 20000)["seconds"]
    cpu = time.process_time() - c
    print(f"{truck_lanes.__file__}: {env_id} {agent}: wall {wall:.2f} s, process CPU {cpu:.2f} s")


if __name__ == "__main__":
    main()
