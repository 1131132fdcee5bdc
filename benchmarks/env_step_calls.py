"""Python function calls per env step, counted by cProfile: a figure that host noise does not move.

``bench_env.py``'s env-step loop (random actions, seed 0, a fresh env, so ``gym.make`` and
the first reset count too), after a warm-up run of 300 steps; prints the calls per step, the
episodes ended (equal counts in two trees mean the same trajectories) and, with ``--top N``,
the N most-called functions. Runs against any tree of the code::

    cd <tree> && PYTHONPATH=<tree>:<tree>/benchmarks python benchmarks/env_step_calls.py \\
        [--env TruckHighway-v0] [--agent agent1] [--steps 2000] [--top 20]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats

from bench_env import env_steps_per_second  # the sibling script

import truck_lanes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--env", default="TruckHighway-v0", choices=["TruckHighway-v0", "TruckOvertake-v0"]
    )
    ap.add_argument("--agent", default="agent1", choices=["agent1", "agent2"])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--top", type=int, default=0, help="list the N most-called functions")
    args = ap.parse_args()
    env_steps_per_second(args.env, args.agent, 300)  # first calls: the kernels' cache load
    prof = cProfile.Profile()
    prof.enable()
    episodes = env_steps_per_second(args.env, args.agent, args.steps)["episodes"]
    prof.disable()
    stats = pstats.Stats(prof)
    per_step = stats.total_calls / args.steps  # type: ignore[attr-defined]
    print(
        f"{truck_lanes.__file__}: {args.env} {args.agent}: {per_step:.1f} Python calls per "
        f"step over {args.steps} steps, {episodes} episodes ended"
    )
    ranked = sorted(stats.stats.items(), key=lambda kv: -kv[1][1])  # type: ignore[attr-defined]
    for (path, _, name), (_, ncalls, *_) in ranked[: args.top]:
        print(f"{ncalls / args.steps:8.2f} per step  {path.rsplit('/', 1)[-1]}:{name}")


if __name__ == "__main__":
    main()
