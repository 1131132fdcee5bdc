"""One simulator workload, with callgrind counting instructions only around it.

Instruction counts do not depend on what else the machine runs, so they compare two commits
on a loaded machine, where wall-clock benchmarks cannot (they miss what costs cycles without
instructions, such as cache misses and atomic reference counts). Run it through
``benchmarks/instructions.sh``, which starts it under ``valgrind --tool=callgrind
--instr-atstart=no`` for this checkout and an earlier commit::

    python benchmarks/instructions.py SCENARIO N eval   # N reference-driver episodes, batched
    python benchmarks/instructions.py SCENARIO N env    # N random-action gymnasium steps

Without valgrind it runs the workload uncounted (a quick check that it works).
"""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym

from truck_lanes import ENV_IDS  # importing the package registers the envs
from truck_lanes.envs.evaluation import evaluate, reference_episodes
from truck_lanes.envs.policies import make_policy


def callgrind(switch: str) -> None:
    """Turn callgrind's instrumentation on or off for this process (when under callgrind)."""
    if os.environ.get("TRUCK_LANES_CALLGRIND"):
        subprocess.run(
            ["callgrind_control", "-i", switch, str(os.getpid())], check=True, capture_output=True
        )


def main() -> None:
    scenario, n, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    if scenario not in ENV_IDS or mode not in ("eval", "env"):
        raise SystemExit(f"usage: {sys.argv[0]} highway|overtake N eval|env")
    # Warm-up outside the count: numba's cache load, first calls, the env's first episodes.
    evaluate(make_policy("stay", scenario), scenario, 2)
    env = gym.make(ENV_IDS[scenario], agent="agent2")
    env.action_space.seed(0)
    env.reset(seed=0)
    for _ in range(50):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    reference_episodes.cache_clear()
    callgrind("on")
    if mode == "eval":
        evaluate(make_policy("reference", scenario), scenario, n)
    else:
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
    callgrind("off")


if __name__ == "__main__":
    main()
