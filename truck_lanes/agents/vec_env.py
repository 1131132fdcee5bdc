"""A single-env VecEnv without SB3's per-step deep copies (docs/training.md, "Speed").

SB3 wraps a plain env in ``Monitor`` and ``DummyVecEnv``. For one env, ``DummyVecEnv`` spends
most of its step on copies: it deep-copies its observation buffer (an ``OrderedDict`` of
arrays) and the list of info dicts on every step. :class:`SingleEnvVecEnv` is a
``DummyVecEnv`` of exactly one env whose ``step_wait`` returns

- a fresh (1, ...) copy of the env's observation (a plain array copy of 27 floats, so SB3 may
  keep it as ``_last_obs`` while the next step runs),
- fresh reward and done arrays,
- a fresh list holding the env's own info dict (not a copy), with SB3's keys added exactly as
  ``DummyVecEnv`` adds them: ``TimeLimit.truncated``, and ``terminal_observation`` before the
  automatic reset.

Everything else (``reset`` with seeds and options, ``get_attr``, ``env_method``,
``env_is_wrapped``, rendering) is ``DummyVecEnv``'s own, and the env itself is not modified:
SB3 and rl-zoo3 can drive it as they always do. :func:`wrap_single_env` adds SB3's ``Monitor``
first, as SB3 does, so the episode statistics (``info["episode"]``, ``rollout/ep_rew_mean``)
are the same.

The info dict is handed over without a copy: an env that reuses one dict object across steps
would need ``DummyVecEnv``. The truck envs build a new dict every step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn


class SingleEnvVecEnv(DummyVecEnv):
    """``DummyVecEnv`` for exactly one env, without the per-step deep copies.

    Args:
        env_fns: one callable that returns the env (the ``DummyVecEnv`` signature).

    Raises:
        ValueError: for more or fewer than one env, or a Dict/Tuple observation space.
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]]) -> None:
        if len(env_fns) != 1:
            raise ValueError(
                f"SingleEnvVecEnv takes exactly one env, got {len(env_fns)}; use DummyVecEnv "
                "or SubprocVecEnv for several"
            )
        super().__init__(env_fns)
        space = self.observation_space
        if not isinstance(space, spaces.Box | spaces.Discrete | spaces.MultiDiscrete):
            raise ValueError(
                f"SingleEnvVecEnv supports Box and discrete observation spaces, not "
                f"{type(space).__name__}; use DummyVecEnv"
            )
        self._obs_shape = (1, *(space.shape or ()))
        self._obs_dtype = space.dtype

    def step_wait(self) -> VecEnvStepReturn:
        """One step of the env, with SB3's VecEnv conventions (see the module doc)."""
        env = self.envs[0]
        obs, reward, terminated, truncated, info = env.step(self.actions[0])
        done = terminated or truncated
        info["TimeLimit.truncated"] = truncated and not terminated
        if done:
            info["terminal_observation"] = obs
            obs, self.reset_infos[0] = env.reset()
        return (
            np.array(obs, dtype=self._obs_dtype).reshape(self._obs_shape),
            np.array([reward], dtype=np.float32),
            np.array([done], dtype=bool),
            [info],
        )


def wrap_single_env(env: gym.Env[Any, Any]) -> SingleEnvVecEnv:
    """``env`` in SB3's ``Monitor`` (unless it has one) inside a :class:`SingleEnvVecEnv`.

    What SB3 does with a plain env (``Monitor`` + ``DummyVecEnv``), minus the copies.
    """
    monitored = env if is_wrapped(env, Monitor) else Monitor(env)
    return SingleEnvVecEnv([lambda: monitored])
