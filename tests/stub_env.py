"""A tiny stand-in for the truck envs: same spaces and episode ends, random dynamics.

Used by the agent tests so they do not depend on the simulator. ``TruckStub-v0`` has the
observation space of SPEC §4 (Box(27), float32), Discrete(3) or Discrete(6) actions, and
episodes of about 40 steps that end either ``terminated`` (a "crash", reward -10) or
``truncated`` (the "800 m" success).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

N_ACTIONS = {"agent1": 3, "agent2": 6}


class StubTruckEnv(gym.Env[np.ndarray, np.int64]):
    """Random-dynamics env with the truck envs' spaces.

    Args:
        agent: "agent1" (3 actions) or "agent2" (6 actions).
        episode_steps: steps until a successful end (``truncated=True``).
        crash_prob: per-step probability of a crash (``terminated=True``).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self, agent: str = "agent2", episode_steps: int = 40, crash_prob: float = 0.01
    ) -> None:
        self.agent = agent
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(27,), dtype=np.float32)
        self.action_space = spaces.Discrete(N_ACTIONS[agent])
        self.episode_steps = episode_steps
        self.crash_prob = crash_prob
        self._t = 0

    def _obs(self) -> np.ndarray:
        obs = self.np_random.uniform(-1.0, 1.0, size=27).astype(np.float32)
        obs[0] = 1.0 - 0.01 * self._t
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._t += 1
        crashed = bool(self.np_random.random() < self.crash_prob)
        reward = -10.0 if crashed else 0.9 + 0.01 * float(action)
        truncated = (not crashed) and self._t >= self.episode_steps
        info = {"collision": crashed, "off_road": False, "distance": 20.0 * self._t}
        return self._obs(), reward, crashed, truncated, info


def register_stub() -> None:
    """Register ``TruckStub-v0`` once."""
    if "TruckStub-v0" not in gym.registry:
        gym.register(id="TruckStub-v0", entry_point=StubTruckEnv)
