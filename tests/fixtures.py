"""Helpers shared by the agent tests: the spaces of a stub buffer, transitions, a trained model."""

from __future__ import annotations

import copy
import functools

import gymnasium as gym
import numpy as np

from truck_lanes.agents import DoubleDQN, net_policy_kwargs

from .stub_env import StubTruckEnv

OBS = gym.spaces.Box(-np.inf, np.inf, shape=(27,), dtype=np.float32)
"""The envs' observation space, unbounded: buffer tests store arbitrary values."""
ACT = gym.spaces.Discrete(6)
"""Agent2's action space."""


def add(buf, k: int, *, done: bool = False, truncated: bool = False) -> None:
    """Store transition ``k``: observation all ``k``, next one ``k + 0.5``, action ``k % 6``,
    reward ``k``."""
    obs = np.full((1, 27), k, np.float32)
    buf.add(
        obs,
        obs + 0.5,
        np.array([k % 6]),
        np.array([float(k)]),
        np.array([done]),
        [{"TimeLimit.truncated": truncated}],
    )


def trained(net: str, manual: bool | None = None) -> DoubleDQN:
    """A model past 200 updates on the stub env, uncompiled (a copy: callers may change it).

    Args:
        net: ``"cnn"`` or ``"fcnn"``.
        manual: ``manual_grad`` of the model: None for the hand-written engine where it
            applies, False for SB3's autograd.
    """
    return copy.deepcopy(_trained(net, manual))


@functools.cache
def _trained(net: str, manual: bool | None) -> DoubleDQN:
    m = DoubleDQN(
        env=StubTruckEnv("agent2"),
        policy_kwargs=net_policy_kwargs(net),
        buffer_size=5000,
        learning_starts=100,
        seed=0,
        manual_grad=manual,
        compile_update=False,
    )
    m.learn(300)
    return m
