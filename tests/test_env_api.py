"""Gymnasium/SB3 API conformance, determinism per seed, and error paths."""

from __future__ import annotations

import hashlib
import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import truck_lanes  # noqa: F401  (registers the envs)
from truck_lanes.envs import ACTION_NAMES, ENV_IDS

# The crossing has Agent2's longitudinal actions only (docs/environments.md).
CASES = [
    (env_id, agent)
    for env_id in ENV_IDS.values()
    for agent in ("agent1", "agent2")
    if not (env_id == ENV_IDS["crossing"] and agent == "agent1")
]


@pytest.mark.parametrize(("env_id", "agent"), CASES)
def test_gymnasium_check_env(env_id: str, agent: str) -> None:
    # Rendering has its own tests (test_rendering.py); "human" needs a display.
    env = gym.make(env_id, agent=agent)
    gym_check_env(env.unwrapped, skip_render_check=True)
    n_actions = 4 if env_id == ENV_IDS["crossing"] else len(ACTION_NAMES[agent])
    assert env.action_space.n == n_actions
    assert env.observation_space.shape == (27,)


@pytest.mark.parametrize(("env_id", "agent"), CASES)
def test_sb3_check_env(env_id: str, agent: str) -> None:
    from stable_baselines3.common.env_checker import check_env

    check_env(gym.make(env_id, agent=agent).unwrapped, warn=False)


def rollout_digest(env_id: str, agent: str, seed: int, steps: int = 300) -> str:
    env = gym.make(env_id, agent=agent)
    env.action_space.seed(seed)
    h = hashlib.sha256()
    obs, _ = env.reset(seed=seed)
    h.update(obs.tobytes())
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        h.update(obs.tobytes())
        h.update(np.float64(r).tobytes())
        if term or trunc:
            obs, _ = env.reset()
            h.update(obs.tobytes())
    return h.hexdigest()


@pytest.mark.parametrize(("env_id", "agent"), CASES)
def test_same_seed_gives_bit_identical_rollouts(env_id: str, agent: str) -> None:
    assert rollout_digest(env_id, agent, 3) == rollout_digest(env_id, agent, 3)
    assert rollout_digest(env_id, agent, 3) != rollout_digest(env_id, agent, 4)


def test_same_seed_is_bit_identical_in_a_fresh_process() -> None:
    code = (
        "import sys; sys.path.insert(0, 'tests'); from test_env_api import rollout_digest;"
        "print(rollout_digest('TruckHighway-v0', 'agent2', 11))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert out == rollout_digest("TruckHighway-v0", "agent2", 11)


def test_episode_depends_only_on_its_seed() -> None:
    env = gym.make("TruckHighway-v0")
    a, _ = env.reset(seed=5)
    env.reset(seed=99)
    for _ in range(3):
        env.step(0)
    b, _ = env.reset(seed=5)
    assert np.array_equal(a, b)


@pytest.mark.parametrize("action", [6, -1, 2.5, "left", None, np.int64(7)])
def test_action_outside_the_space_raises_a_clear_error(action: object) -> None:
    env = gym.make("TruckHighway-v0", agent="agent2").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action=.* is not in the action space Discrete\(6\)"):
        env.step(action)


def test_step_before_reset_raises() -> None:
    env = gym.make("TruckHighway-v0").unwrapped
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"agent": "agent3"}, r"agent='agent3' is not allowed: choose one of agent1, agent2"),
        ({"render_mode": "video"}, r"render_mode='video' is not allowed"),
        ({"sim": {"idm": {"TT": 1.0}}}, r"unknown field idm\.'TT'; allowed fields: d0, T"),
        ({"sim": {"idmm": {}}}, r"unknown field sim\.'idmm'"),
        ({"sim": {"scenario": {"ego_lane": 5}}}, r"scenario\.ego_lane=5 is out of range"),
        ({"sim": {"dt": 0.5}}, r"sim\.dt=0\.5 is out of range: allowed \(0, 0\.1\]"),
        ({"sim": {"idm": {"a": -1.0}}}, r"idm\.a=-1\.0 is out of range: allowed > 0"),
        ({"reward": {"colision": -5}}, r"unknown field reward\.'colision'"),
    ],
)
# gym.make warns of an unknown render mode before the env's own check refuses it.
@pytest.mark.filterwarnings("ignore:.*render_mode='video'.*:UserWarning")
def test_bad_constructor_argument_names_the_argument(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make("TruckHighway-v0", **kwargs)


def test_env_pickles_mid_episode() -> None:
    env = gym.make("TruckHighway-v0").unwrapped
    env.reset(seed=1)
    env.step(0)
    clone = pickle.loads(pickle.dumps(env))
    assert np.array_equal(env.step(3)[0], clone.step(3)[0])
