"""Cost of the ensemble's update per member, against DoubleDQN's compiled update.

In one process, on one thread with flushed denormals, for each net (CNN, FCNN): today's
single-network compiled update (:class:`~truck_lanes.agents.dqn.DoubleDQN`, K = 1 without a
member axis) and :class:`~truck_lanes.agents.ensemble.EnsembleDQN` with K = 1, 5 and 10
members (the member axis, with priors), each compiled as training runs it. Every model learns
on ``TruckHighway-v0`` (Agent2) for ``--warmup`` random steps, then does ``--updates``
updates after a compile; the figure is the main thread's CPU time per update
(``time.thread_time``, so that other processes on the machine count for little), the best of
``--reps`` repeats. With ``--steps``, whole training steps (env step, storage, update) are
timed too, the median of ``--reps`` blocks of that many steps, for DoubleDQN and K = 10.
Finally the state memory of a K = 10 ensemble with a 500,000-transition replay memory.

    python benchmarks/bench_ensemble.py --out results/benchmarks/ensemble.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import truck_lanes  # noqa: F401  (registers the envs)
from truck_lanes.agents.dqn import DoubleDQN, paper_policy_kwargs
from truck_lanes.agents.ensemble import EnsembleDQN, MaskedReplayBuffer
from truck_lanes.agents.networks import net_policy_kwargs
from truck_lanes.agents.vec_env import wrap_single_env


def make(net: str, k: int | None, warmup: int) -> DoubleDQN:
    env = wrap_single_env(gym.make("TruckHighway-v0", agent="agent2"))
    kwargs: dict[str, Any] = dict(
        env=env,
        policy_kwargs=paper_policy_kwargs(net_policy_kwargs(net)),
        buffer_size=100_000,
        learning_starts=warmup,
        seed=0,
        compile_update=True,
    )
    if k is None:
        return DoubleDQN(**kwargs)
    return EnsembleDQN(n_members=k, **kwargs)


def update_cost(model: DoubleDQN, updates: int, reps: int) -> float:
    """CPU seconds per update, best of ``reps`` blocks of ``updates``."""
    engine = model._engine
    assert engine is not None and engine.ready(model)
    engine.update(model, 5, 32)  # compiles
    assert engine.compiled, "the update did not compile"
    best = float("inf")
    for _ in range(reps):
        t0 = time.thread_time()
        engine.update(model, updates, 32)
        best = min(best, (time.thread_time() - t0) / updates)
    return best


def step_cost(model: DoubleDQN, steps: int, reps: int) -> float:
    """CPU seconds per training step (act, env step, store, update), median of ``reps``."""
    times = []
    for _ in range(reps):
        t0 = time.thread_time()
        model.learn(steps, reset_num_timesteps=False)
        times.append((time.thread_time() - t0) / steps)
    return statistics.median(times)


def state_memory(k: int, buffer_size: int) -> dict[str, float]:
    """Bytes of a K-member CNN and FCNN ensemble's parameters, RMSprop state and replay."""
    env = gym.make("TruckHighway-v0", agent="agent2")
    out: dict[str, float] = {}
    for net in ("cnn", "fcnn"):
        m = EnsembleDQN(
            env=env, policy_kwargs=net_policy_kwargs(net), n_members=k, buffer_size=10, seed=0
        )
        n = sum(p.numel() for p in m.q_net.parameters())
        # online, target, prior, RMSprop average: four (K, P) float32 tensors
        out[f"{net}_networks_MB"] = 4 * 4 * n / 1e6
    buf = MaskedReplayBuffer(buffer_size, env.observation_space, env.action_space, n_members=k)
    arrays = [buf.observations, buf.next_observations, buf.actions, buf.rewards, buf.dones]
    arrays += [buf.timeouts, buf.terminals, buf.masks]
    out["replay_MB"] = sum(a.nbytes for a in arrays) / 1e6
    out["replay_masks_MB"] = buf.masks.nbytes / 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nets", nargs="+", default=["cnn", "fcnn"])
    ap.add_argument("--members", nargs="+", type=int, default=[1, 5, 10])
    ap.add_argument("--warmup", type=int, default=2000)
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--steps", type=int, default=0, help="also time whole training steps")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    th.set_num_threads(1)
    th.set_flush_denormal(True)
    record: dict[str, Any] = {
        "command": "python benchmarks/bench_ensemble.py " + " ".join(sys.argv[1:]),
        "torch": th.__version__,
        "load_average_at_start": os.getloadavg(),
        "clock": "time.thread_time (CPU time of the main thread)",
    }
    for net in args.nets:
        rec: dict[str, Any] = {}
        models: dict[str, DoubleDQN] = {}
        for k in [None, *args.members]:
            name = "double_dqn" if k is None else f"ensemble_k{k}"
            m = make(net, k, args.warmup)
            m.learn(args.warmup + 10)
            cost = update_cost(m, args.updates, args.reps)
            rec[f"{name}_update_us"] = cost * 1e6
            if k is not None:
                rec[f"{name}_update_us_per_member"] = cost * 1e6 / k
                rec[f"{name}_update_ratio_to_double_dqn"] = cost * 1e6 / rec["double_dqn_update_us"]
            models[name] = m
            print(f"[{net}] {name}: {cost * 1e6:,.0f} µs per update", flush=True)
        if args.steps:
            for name in ("double_dqn", f"ensemble_k{max(args.members)}"):
                cost = step_cost(models[name], args.steps, args.reps)
                rec[f"{name}_train_step_us"] = cost * 1e6
                print(f"[{net}] {name}: {cost * 1e6:,.0f} µs per training step", flush=True)
            k_max = f"ensemble_k{max(args.members)}"
            rec["train_step_ratio"] = (
                rec[f"{k_max}_train_step_us"] / rec["double_dqn_train_step_us"]
            )
        record[net] = rec
    record["memory_k10_500k"] = state_memory(10, 500_000)
    print(json.dumps(record, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
