"""Where a DoubleDQN training step spends its time, component by component.

Run::

    python benchmarks/profile_train_step.py [--reps 2000] [--out results/benchmarks/profile.json]

Times, in µs per call on one thread, in isolation: the mini-batch sample, the online forward
over ``cat(s, s')``, the target forward, the whole update (hand-written passes and autograd),
the greedy action for one observation and one env step.

Then, inside ``learn()`` at ε = 0.1 (``in_learn_*``), per env step: the update (``train``),
the greedy action, SB3's ``_store_transition``, the VecEnv step (wrappers and
``DummyVecEnv`` included) and the rest (SB3's loop, callbacks, logger), for the
hand-written path (``manual``) and for the compiled update the CLI uses (``compiled``, whose
greedy action comes with the update). Parts cost more in the loop than in isolation, since
the caches are colder.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from hydra import compose, initialize_config_dir, initialize_config_module
from omegaconf import OmegaConf
from stable_baselines3.common.logger import configure

import truck_lanes  # noqa: F401
from truck_lanes.agents import DoubleDQN
from truck_lanes.agents.config import RunConfig
from truck_lanes.agents.manual import ManualQNet
from truck_lanes.agents.training import make_env, make_model
from truck_lanes.run import CONFIG_PATH


def per_call_us(fn: Callable[[], Any], reps: int) -> float:
    for _ in range(min(reps // 10, 200)):
        fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1e6


def _hydra_config() -> Any:
    """Hydra's config search path of ``python -m truck_lanes.run``."""
    if CONFIG_PATH.startswith("pkg://"):
        return initialize_config_module(CONFIG_PATH.removeprefix("pkg://"), version_base="1.3")
    return initialize_config_dir(config_dir=CONFIG_PATH, version_base="1.3")


def paper_model(net: str, learning_starts: int, **overrides: Any) -> DoubleDQN:
    """The model ``python -m truck_lanes.run net=<net>`` trains (Agent2, highway), with a
    50,000-transition replay memory and the given ``learning_starts``."""
    with _hydra_config():
        composed = compose(
            "config",
            overrides=[
                f"net={net}",
                "train.buffer_size=50000",
                f"train.learning_starts={learning_starts}",
            ],
        )
    cfg = OmegaConf.to_object(composed)
    assert isinstance(cfg, RunConfig)
    return make_model(cfg, make_env(cfg), **overrides)


def profile(net: str, reps: int) -> dict[str, float]:
    model = paper_model(net, 3000, compile_update=False)
    model.learn(3000)  # fills the buffer with random-action transitions, no update yet
    batch = model.replay_buffer.sample_tensors(32)  # type: ignore[union-attr]
    obs, _, next_obs, _, _ = batch
    m_on, m_tg = ManualQNet(model.q_net), ManualQNet(model.q_net_target)
    assert m_on is not None
    auto = paper_model(net, 10, manual_grad=False)

    def autograd_update() -> None:
        loss, _ = auto._loss(batch)
        auto.policy.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        auto.policy.optimizer.step()

    one_obs = obs[:1].numpy()
    step_env = gym.make("TruckHighway-v0", agent="agent2")
    step_env.reset(seed=0)
    rng = np.random.default_rng(0)

    def env_step() -> None:
        _, _, term, trunc, _ = step_env.step(int(rng.integers(6)))
        if term or trunc:
            step_env.reset()

    with th.no_grad():
        out = {
            "sample_batch": per_call_us(lambda: model.replay_buffer.sample_tensors(32), reps),  # type: ignore[union-attr]
            "online_forward_cat_s_s1": per_call_us(
                lambda: m_on.forward(th.cat((obs, next_obs))), reps
            ),
            "target_forward": per_call_us(lambda: m_tg.q_values(next_obs), reps),
        }
    # train(1, 32) of the uncompiled hand-written engine: sampling included.
    model.set_logger(configure(None, []))
    out["update_manual"] = per_call_us(lambda: model.train(1, 32), reps)
    out["update_autograd"] = per_call_us(autograd_update, reps)
    out["greedy_action"] = per_call_us(lambda: model.greedy_actions(one_obs), reps)
    out["env_step"] = per_call_us(env_step, reps)
    n = max(reps, 2000)
    for name, m in (("manual", model), ("compiled", compiled_model(net))):
        for part, us in in_situ(m, n).items():
            out[f"in_learn_{name}_{part}"] = us
    return out


def compiled_model(net: str) -> DoubleDQN:
    """A model on the CLI's default path (``compile_update=True``), past its compile."""
    m = paper_model(net, 3000)
    m.learn(3200)
    return m


def in_situ(model: DoubleDQN, n: int) -> dict[str, float]:
    """µs per env step of each part, timed inside ``learn()`` (caches as in a real run).

    ε is set to its final 0.1, as for 1.5M of a run's 2M steps.
    """
    model.exploration_initial_eps = model.exploration_final_eps = 0.1
    acc: dict[str, float] = {"train": 0.0, "greedy_action": 0.0, "store": 0.0, "env_step": 0.0}

    def timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            result = fn(*args, **kwargs)
            acc[name] += time.perf_counter() - t0
            return result

        return wrapper

    model.train = timed("train", model.train)  # type: ignore[method-assign]
    model.greedy_actions = timed("greedy_action", model.greedy_actions)  # type: ignore[method-assign]
    model._store_transition = timed("store", model._store_transition)  # type: ignore[method-assign]
    venv = model.get_env()
    assert venv is not None
    venv.step = timed("env_step", venv.step)  # type: ignore[method-assign]
    t0 = time.perf_counter()
    model.learn(n, reset_num_timesteps=False)
    total = time.perf_counter() - t0
    out = {k: v / n * 1e6 for k, v in acc.items()}
    out["sb3_loop_and_callbacks"] = (total - sum(acc.values())) / n * 1e6
    out["total"] = total / n * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    th.set_num_threads(1)
    th.set_flush_denormal(True)
    result: dict[str, Any] = {
        "command": "python benchmarks/profile_train_step.py "
        f"--reps {args.reps}" + (f" --out {args.out}" if args.out else "")
    }
    for net in ("cnn", "fcnn"):
        result[net] = profile(net, args.reps if net == "cnn" else max(args.reps // 4, 200))
        print(f"[{net}] µs per call: " + ", ".join(f"{k} {v:.0f}" for k, v in result[net].items()))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
