"""Cost of the safety layers: CPU time per decision with ``safety`` off, ``rules`` and ``on``.

Two measurements, each reported with its ratio to ``off`` (docs/safety.md, "Cost"):

- ``env``: steps of one ``TruckHighway-v0`` / ``TruckOvertake-v0`` env with random Agent2
  actions, plain and under :class:`~truck_lanes.envs.safety.SafetyWrapper` (the cost per
  step of shielded training, without the learner);
- ``harness``: a batched evaluation of the scripted Agent2 driver (``--episodes`` episodes,
  one batch), plain and under :class:`~truck_lanes.envs.safety.SafetyLayer`: CPU time per
  decision per episode.

Process CPU time (``time.process_time``), so that other load on a shared machine counts less
than in wall time. Run from the repository root::

    python benchmarks/bench_shield.py [--steps 3000] [--episodes 1000] [--skip-harness]
        [--skip-env] [--modes off,rules,on] [--futures constant,top,bottom]

``--futures`` sets the shield's futures (:attr:`~truck_lanes.envs.safety.SafetyParams.futures`;
default: its default), for comparing the cost of a set with another.

A random policy's episodes end at different times under each mode (the rule layer vetoes
the lane changes that end them early, and a reset costs more than a step), so ``env`` rows
compare modes on different mixes of steps and resets.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import truck_lanes  # noqa: F401  (registers the Truck* ids)
from truck_lanes.envs import SafetyLayer, SafetyWrapper, ScriptedDriver, evaluate, make_sim_params
from truck_lanes.envs.evaluation import reference_episodes
from truck_lanes.envs.safety import SafetyParams

MODES = ("off", "rules", "on")
SEED_BASE = 2_000_000_000
"""The tuning seeds of docs/safety.md, apart from the evaluation's."""


def env_cpu_per_step(
    env_id: str, mode: str, steps: int, params: SafetyParams | None = None
) -> float:
    """CPU seconds per env step with random Agent2 actions (episodes reset as they end)."""
    env: gym.Env = gym.make(env_id, agent="agent2")
    if mode != "off":
        env = SafetyWrapper(env, params, mode=mode)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(50):  # compile or load the kernels outside the timing
        if any(env.step(int(rng.integers(6)))[2:4]):
            env.reset()
    t0 = time.process_time()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(6)))
        if terminated or truncated:
            env.reset()
    return (time.process_time() - t0) / steps


def harness_cpu_per_decision(
    scenario: str, mode: str, episodes: int, params: SafetyParams | None = None
) -> float:
    """CPU seconds per decision per episode of a batched evaluation of scripted Agent2."""
    policy = ScriptedDriver("agent2")
    layered = policy if mode == "off" else SafetyLayer(policy, params, mode=mode)
    evaluate(layered, scenario, 2)  # compile or load the kernels outside the timing
    # The reference's episodes (p̃'s denominator) are cached per seed set: outside the timing.
    reference_episodes(make_sim_params(scenario), SEED_BASE, episodes)
    t0 = time.process_time()
    r = evaluate(layered, scenario, episodes, seed_base=SEED_BASE)
    return (time.process_time() - t0) / r.episodes.steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--skip-harness", action="store_true")
    ap.add_argument("--skip-env", action="store_true")
    ap.add_argument("--modes", default=",".join(MODES), help="comma-separated; off is the base")
    ap.add_argument("--futures", default=None, help="the shield's futures, comma-separated")
    args = ap.parse_args()
    modes = args.modes.split(",")
    params = None if args.futures is None else SafetyParams(futures=tuple(args.futures.split(",")))
    futures = f" futures={args.futures}" if args.futures else ""
    for env_id in () if args.skip_env else ("TruckHighway-v0", "TruckOvertake-v0"):
        base = env_cpu_per_step(env_id, "off", args.steps)
        for mode in modes:
            t = base if mode == "off" else env_cpu_per_step(env_id, mode, args.steps, params)
            print(
                f"env {env_id} agent2 random, safety={mode}{futures}: "
                f"{1e3 * t:.3f} ms CPU per step "
                f"({t / base:.2f}x off)",
                flush=True,
            )
    if args.skip_harness:
        return
    for scenario in ("highway", "overtake"):
        base = harness_cpu_per_decision(scenario, "off", args.episodes)
        for mode in modes:
            t = (
                base
                if mode == "off"
                else harness_cpu_per_decision(scenario, mode, args.episodes, params)
            )
            print(
                f"harness {scenario} scripted-agent2, {args.episodes} episodes, "
                f"safety={mode}{futures}: "
                f"{1e3 * t:.3f} ms CPU per decision per episode ({t / base:.2f}x off)",
                flush=True,
            )


if __name__ == "__main__":
    main()
