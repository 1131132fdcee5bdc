import pickle

import pytest
import torch as th

from truck_lanes.agents import DoubleDQN, PaperReplayBuffer, net_policy_kwargs

from .fixtures import ACT, OBS, add
from .stub_env import StubTruckEnv


def test_drop_last_transition_leaves_out_truncated_and_keeps_terminal():
    buf = PaperReplayBuffer(100, OBS, ACT, device="cpu", drop_last_transition=True)
    add(buf, 0)
    add(buf, 1, done=True, truncated=True)  # successful end at 800 m: not stored
    add(buf, 2, done=True)  # crash: stored as terminal
    assert buf.size() == 2 and buf.n_dropped == 1
    assert buf.observations[:2, 0, 0].tolist() == [0.0, 2.0]
    assert buf.dones[:2, 0].tolist() == [0.0, 1.0]
    assert buf.terminals[:2, 0].tolist() == [0.0, 1.0]
    b = buf.sample_tensors(256)
    stored = {0.0: 0.0, 2.0: 1.0}
    for o, d, r in zip(
        b.observations[:, 0].tolist(), b.dones[:, 0].tolist(), b.rewards[:, 0].tolist(), strict=True
    ):
        assert stored[o] == d and r == o
    assert 1.0 not in b.observations[:, 0].tolist()


def test_without_drop_truncated_transitions_bootstrap_like_sb3():
    buf = PaperReplayBuffer(100, OBS, ACT, device="cpu", drop_last_transition=False)
    add(buf, 1, done=True, truncated=True)
    add(buf, 2, done=True)
    assert buf.size() == 2 and buf.n_dropped == 0
    assert buf.timeouts[:2, 0].tolist() == [1.0, 0.0]
    b = buf.sample(64)
    for o, d in zip(b.observations[:, 0].tolist(), b.dones[:, 0].tolist(), strict=True):
        assert d == (1.0 if o == 2.0 else 0.0)  # the time-out is not terminal


def test_sample_matches_stored_fields_and_pickles():
    buf = PaperReplayBuffer(10, OBS, ACT, device="cpu")
    for k in range(13):  # wraps around
        add(buf, k)
    assert buf.full and buf.size() == 10
    b = buf.sample_tensors(500)
    assert b.observations.dtype == th.float32 and b.actions.dtype == th.int64
    th.testing.assert_close(b.next_observations, b.observations + 0.5)
    assert set(b.observations[:, 0].tolist()) == set(map(float, range(3, 13)))
    assert (b.actions[:, 0] == b.observations[:, 0].long() % 6).all()
    clone = pickle.loads(pickle.dumps(buf))
    add(clone, 99)  # the torch views follow the restored arrays
    assert 99.0 in clone.sample_tensors(2000).observations[:, 0].tolist()


def test_drop_needs_single_env():
    with pytest.raises(ValueError, match="n_envs=1"):
        PaperReplayBuffer(10, OBS, ACT, n_envs=2, drop_last_transition=True)


class CountingStub(StubTruckEnv):
    def __init__(self):
        super().__init__("agent2", episode_steps=15, crash_prob=0.03)
        self.n_steps = self.n_truncated = self.n_terminated = 0

    def step(self, action):
        out = super().step(action)
        self.n_steps += 1
        self.n_terminated += out[2]
        self.n_truncated += out[3]
        return out


@pytest.mark.parametrize("drop", [True, False])
def test_training_stores_every_transition_but_successful_ends(drop):
    env = CountingStub()
    m = DoubleDQN(
        env=env,
        policy_kwargs=net_policy_kwargs("cnn"),
        buffer_size=5000,
        learning_starts=2000,
        drop_last_transition=drop,
        seed=1,
    )
    m.learn(1500)
    buf = m.replay_buffer
    assert env.n_truncated > 50 and env.n_terminated > 10
    n = buf.size()
    if drop:
        assert n == env.n_steps - env.n_truncated and buf.n_dropped == env.n_truncated
        assert buf.timeouts[:n].sum() == 0
    else:
        assert n == env.n_steps and buf.timeouts[:n].sum() == env.n_truncated
    # Every crash is stored with done = 1 and counts as terminal.
    assert buf.dones[:n].sum() == env.n_terminated + (0 if drop else env.n_truncated)
    assert buf.terminals[:n].sum() == env.n_terminated
    assert (buf.rewards[:n][buf.terminals[:n] == 1] == -10.0).all()
