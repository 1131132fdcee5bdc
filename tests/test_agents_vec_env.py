import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from truck_lanes.agents import DoubleDQN, net_policy_kwargs
from truck_lanes.agents.vec_env import SingleEnvVecEnv, wrap_single_env

from .stub_env import StubTruckEnv


def _pair(episode_steps: int = 7) -> tuple[DummyVecEnv, SingleEnvVecEnv]:
    ref = DummyVecEnv([lambda: Monitor(StubTruckEnv("agent2", episode_steps, crash_prob=0.1))])
    lean = wrap_single_env(StubTruckEnv("agent2", episode_steps, crash_prob=0.1))
    for v in (ref, lean):
        v.seed(3)
    return ref, lean


def test_steps_match_dummy_vec_env_including_sb3_info_keys_and_episode_stats():
    ref, lean = _pair()
    np.testing.assert_array_equal(ref.reset(), lean.reset())
    rng = np.random.default_rng(0)
    kept = []
    n_done = {"terminated": 0, "truncated": 0}
    for _ in range(200):
        a = rng.integers(6, size=(1,))
        o1, r1, d1, i1 = ref.step(a)
        o2, r2, d2, i2 = lean.step(a)
        assert o2.shape == o1.shape == (1, 27) and o2.dtype == o1.dtype
        np.testing.assert_array_equal(o1, o2)
        assert r2.dtype == r1.dtype and d2.dtype == d1.dtype
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(d1, d2)
        assert i1[0].keys() == i2[0].keys()
        assert i1[0]["TimeLimit.truncated"] == i2[0]["TimeLimit.truncated"]
        if d1[0]:
            n_done["truncated" if i1[0]["TimeLimit.truncated"] else "terminated"] += 1
            np.testing.assert_array_equal(
                i1[0]["terminal_observation"], i2[0]["terminal_observation"]
            )
            ep1, ep2 = i1[0]["episode"], i2[0]["episode"]  # Monitor's statistics
            assert (ep1["r"], ep1["l"]) == (ep2["r"], ep2["l"])
        kept.append((o2, o2.copy()))
    assert n_done["terminated"] > 0 and n_done["truncated"] > 0  # both ends were exercised
    # Each returned observation is its own array: later steps never overwrite it.
    for o, snapshot in kept:
        np.testing.assert_array_equal(o, snapshot)
    assert lean.env_is_wrapped(Monitor) == [True]
    m = lean.envs[0]
    assert isinstance(m, Monitor) and len(m.get_episode_rewards()) == sum(n_done.values())


def test_sb3_dqn_learns_the_same_on_either_vec_env():
    def model(venv):
        return DQN(
            "MlpPolicy",
            venv,
            policy_kwargs={"net_arch": [16]},
            learning_starts=50,
            buffer_size=1000,
            seed=0,
            device="cpu",
        )

    # One after the other: SB3 seeds the global generators when a model is built.
    ref, lean = _pair()
    a = model(ref)
    a.learn(200)
    b = model(lean)
    b.learn(200)
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        th.testing.assert_close(p, q, rtol=0, atol=0)
    assert [e["r"] for e in a.ep_info_buffer] == [e["r"] for e in b.ep_info_buffer]
    assert len(b.ep_info_buffer) > 0


def test_double_dqn_on_the_lean_vec_env_keeps_its_replay_rule():
    env = wrap_single_env(StubTruckEnv("agent2", episode_steps=10, crash_prob=0.0))
    m = DoubleDQN(
        env=env,
        policy_kwargs=net_policy_kwargs("cnn"),
        buffer_size=1000,
        learning_starts=1000,  # no update needed: this is about what gets stored
        seed=0,
    )
    m.learn(100)
    # Every episode ends truncated after 10 steps; the paper's rule drops each last one.
    assert m.replay_buffer.n_dropped == 10  # type: ignore[union-attr]
    assert m.replay_buffer.size() == 90  # type: ignore[union-attr]


def test_rejects_several_envs_and_dict_spaces():
    with pytest.raises(ValueError, match="exactly one env"):
        SingleEnvVecEnv([StubTruckEnv, StubTruckEnv])

    class DictEnv(StubTruckEnv):
        def __init__(self) -> None:
            super().__init__()
            import gymnasium as gym

            self.observation_space = gym.spaces.Dict({"x": self.observation_space})

    with pytest.raises(ValueError, match="Dict"):
        SingleEnvVecEnv([DictEnv])
