"""Cost of prioritized replay per training step, as a ratio to uniform replay.

Two measurements, each variant repeated in turn (A B C A B C ...) so that a loaded machine
slows all of them alike; the ratios of medians taken in the same run are the result.

1. **Training steps/s** of DoubleDQN on TruckHighway-v0 with Agent2-CNN (one thread, flushed
   denormals, batch 32, one update per env step), after ``learning_starts`` plus 200 updates
   (past any ``torch.compile``):
   - ``uniform``: what ``python -m truck_lanes.run`` runs (``compile_update=True``);
   - ``uniform_autograd``: the autograd reference engine (``manual_grad=False``);
   - ``per``: ``replay=per`` with the same flags as ``uniform``.
   With ``--full``, each model's replay buffer holds ``--replay-size`` transitions (the
   paper's 500,000) before the timed steps, as in the second half of a 2M-step run; without
   it, the buffer holds the bench's few thousand, so its trees and storage stay in cache.
   ``--eps 0.1`` fixes ε at its final value, as in most of a 2M-step run.
2. **Replay only**, at the paper's 500,000 transitions: one uniform ``sample_tensors(32)``
   against one PER ``sample(32)`` plus ``update_priorities`` of that batch.

Usage::

    python benchmarks/bench_per.py                       # ~3 minutes on a free core
    python benchmarks/bench_per.py --steps 3000 --repeats 3 --out results/benchmarks/per.json
    python benchmarks/bench_per.py --full --out results/benchmarks/per_full.json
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
from bench_training import Timer, run_config  # the sibling script: one home for both

import truck_lanes  # noqa: F401  (registers the envs)
from truck_lanes.agents import DoubleDQN, PaperReplayBuffer, training
from truck_lanes.agents.per import PrioritizedReplayBuffer
from truck_lanes.agents.vec_env import wrap_single_env

OBS = gym.spaces.Box(-np.inf, np.inf, shape=(27,), dtype=np.float32)
ACT = gym.spaces.Discrete(6)


def make_model(
    variant: str, warmup: int, buffer_size: int | None = None, eps: float | None = None
) -> DoubleDQN:
    """The model ``python -m truck_lanes.run`` builds (bench_training's composed config)."""
    overrides = [f"train.compile_update={str(variant != 'uniform_autograd').lower()}"]
    if eps is not None:
        overrides += [f"train.exploration_initial_eps={eps}", f"train.exploration_final_eps={eps}"]
    if buffer_size is not None:
        overrides.append(f"train.buffer_size={buffer_size}")
    if variant == "per":
        overrides.append("replay=per")
    cfg = run_config("cnn", warmup, *overrides)
    extra = {"manual_grad": False} if variant == "uniform_autograd" else {}
    return training.make_model(cfg, wrap_single_env(training.make_env(cfg)), **extra)


def train_rate(
    variant: str, steps: int, warmup: int, full: int | None = None, eps: float | None = None
) -> float:
    """Train steps/s; ``full``: a replay buffer of that size, filled before learning starts;
    ``eps``: a fixed ε (None: the paper's schedule, ε ≈ 1 this early)."""
    model = make_model(variant, warmup, full, eps)
    if full is not None:
        buf = model.replay_buffer
        assert isinstance(buf, PaperReplayBuffer) and buf.buffer_size == full
        fill(buf, full)
    timer = Timer(warmup + 200)
    model.learn(warmup + 200 + steps, callback=timer)
    return timer.steps_per_second


def fill(buf: PaperReplayBuffer, n: int) -> None:
    """Fill the storage directly (as ``add`` would) and give PER random priorities."""
    rng = np.random.default_rng(0)
    buf.observations[:n] = rng.standard_normal((n, 1, 27), dtype=np.float32)
    buf.next_observations[:n] = rng.standard_normal((n, 1, 27), dtype=np.float32)
    buf.actions[:n] = rng.integers(0, 6, (n, 1, 1))
    buf.pos, buf.full = 0, True
    if isinstance(buf, PrioritizedReplayBuffer):
        buf.update_priorities(np.arange(n), rng.exponential(size=n))


def replay_us(n: int, reps: int) -> dict[str, float]:
    """µs per uniform sample, and per PER sample + priority update, medians of 5 rounds."""
    uni = PaperReplayBuffer(n, OBS, ACT, device="cpu")
    per = PrioritizedReplayBuffer(n, OBS, ACT, device="cpu", reports_td_errors=True)
    fill(uni, n)
    fill(per, n)
    td = th.rand(32)

    def uniform_step() -> None:
        uni.sample_tensors(32)

    def per_step() -> None:
        b = per.sample(32)
        per.update_priorities(b.indices, td)

    out: dict[str, list[float]] = {"uniform_sample_us": [], "per_sample_and_update_us": []}
    per_step()  # compile the trees' kernels
    out_fns = (("uniform_sample_us", uniform_step), ("per_sample_and_update_us", per_step))
    for _ in range(5):
        for key, fn in out_fns:
            t0 = time.perf_counter()
            for _ in range(reps):
                fn()
            out[key].append((time.perf_counter() - t0) / reps * 1e6)
    return {k: statistics.median(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=4000, help="timed env steps per repeat")
    ap.add_argument("--warmup", type=int, default=1000, help="learning_starts")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--replay-size", type=int, default=500_000)
    ap.add_argument(
        "--full", action="store_true", help="time training on a buffer filled to --replay-size"
    )
    ap.add_argument("--eps", type=float, default=None, help="fixed ε (default: the schedule)")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = ap.parse_args()
    th.set_num_threads(1)
    th.set_flush_denormal(True)
    record: dict[str, Any] = {
        "command": "python benchmarks/bench_per.py " + " ".join(sys.argv[1:]),
        "torch": th.__version__,
        "load_average_at_start": os.getloadavg(),
    }
    micro = replay_us(args.replay_size, 2000)
    record.update(micro)
    record["replay_ratio_per_to_uniform"] = (
        micro["per_sample_and_update_us"] / micro["uniform_sample_us"]
    )
    print(
        f"replay at {args.replay_size:,}: uniform sample {micro['uniform_sample_us']:.1f} µs, "
        f"PER sample + update {micro['per_sample_and_update_us']:.1f} µs "
        f"(x{record['replay_ratio_per_to_uniform']:.2f})",
        flush=True,
    )
    variants = ("uniform", "uniform_autograd", "per")
    rates: dict[str, list[float]] = {v: [] for v in variants}
    for r in range(args.repeats):
        for v in variants:
            rates[v].append(
                train_rate(
                    v, args.steps, args.warmup, args.replay_size if args.full else None, args.eps
                )
            )
            print(f"repeat {r}: {v} {rates[v][-1]:,.0f} train steps/s", flush=True)
    med = {v: statistics.median(x) for v, x in rates.items()}
    record["train_steps_per_s"] = rates
    record["median_train_steps_per_s"] = med
    record["per_cost_per_step_vs_uniform"] = med["uniform"] / med["per"]
    record["per_cost_per_step_vs_uniform_autograd"] = med["uniform_autograd"] / med["per"]
    record["load_average_at_end"] = os.getloadavg()
    print(
        f"time per training step, PER / uniform: x{record['per_cost_per_step_vs_uniform']:.2f} "
        f"(uniform {med['uniform']:,.0f}, PER {med['per']:,.0f} steps/s); PER / uniform "
        f"autograd: x{record['per_cost_per_step_vs_uniform_autograd']:.2f} "
        f"({med['uniform_autograd']:,.0f} steps/s); load {record['load_average_at_end']}"
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
