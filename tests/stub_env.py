"""A tiny stand-in for the truck envs: same spaces and episode ends, random dynamics.

Used by the agent tests so they do not depend on the simulator. ``TruckStub-v0`` has the
observation space of docs/environments.md (Box(27), float32), Discrete(3) or Discrete(6)
actions, and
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

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium API)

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


class StubEvalResult:
    """The fields of ``truck_lanes.envs.evaluation.EvalResult`` that training reads."""

    def __init__(
        self, pi: np.ndarray, crashed: np.ndarray, shares: dict[str, float], wall_time: float
    ) -> None:
        self.pi = pi
        self.collision_free = float(1.0 - crashed.mean())
        self.performance_index = float(pi.mean())
        self.action_shares = shares
        self.reference_collision_free = 1.0
        self.near_collisions = 0.0
        self.mean_speed = 20.0
        self.n_episodes = len(pi)
        self.wall_time = wall_time

    def pi_histogram(self) -> np.ndarray:
        edges = np.linspace(0.0, 1.5, 61)
        return np.histogram(np.clip(self.pi, 0.0, 1.5 - 1e-9), bins=edges)[0]

    def as_row(self) -> dict[str, float]:
        row = {
            "collision_free": self.collision_free,
            "performance_index": self.performance_index,
            "performance_index_std": float(self.pi.std()),
            "near_collisions": self.near_collisions,
            "mean_speed": self.mean_speed,
        }
        row.update({f"action_share/{k}": v for k, v in self.action_shares.items()})
        row.update({f"pi_hist/{i}": float(c) for i, c in enumerate(self.pi_histogram())})
        row["wall_time"] = self.wall_time
        return row


STUB_ACTION_NAMES = {
    "agent1": ("stay", "left", "right"),
    "agent2": ("keep", "brake2", "brake9", "accel2", "left", "right"),
}


def evaluate_stub(
    policy: Any,
    scenario: str = "highway",
    n_episodes: int = 1000,
    *,
    sim: Any = None,
    seed_base: int = 1_000_000_000,
    progress: bool = False,
) -> StubEvalResult:
    """Run ``policy`` greedily on the stub env with seeds ``seed_base + i`` (batch of 1)."""
    import time

    t0 = time.perf_counter()
    env = StubTruckEnv(agent=policy.agent)
    n_actions = int(env.action_space.n)
    counts = np.zeros(n_actions)
    pi = np.zeros(n_episodes)
    crashed = np.zeros(n_episodes, dtype=bool)
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed_base + i)
        done = False
        steps = 0
        while not done:
            a = int(policy.act(obs[None, :], None, np.array([0]))[0])
            counts[a] += 1
            obs, _, term, trunc, _ = env.step(a)
            steps += 1
            done = term or trunc
            crashed[i] = term
        pi[i] = steps / env.episode_steps
    names = STUB_ACTION_NAMES[policy.agent]
    shares = {names[k]: float(counts[k] / counts.sum()) for k in range(n_actions)}
    return StubEvalResult(pi, crashed, shares, time.perf_counter() - t0)


register_stub()
