import copy

import numpy as np
import pytest
import torch as th

from truck_lanes.agents import DoubleDQN, net_policy_kwargs
from truck_lanes.agents.manual import ManualQNet

from .stub_env import StubTruckEnv


def trained(net: str, manual: bool | None = None) -> DoubleDQN:
    m = DoubleDQN(
        env=StubTruckEnv("agent2"),
        policy_kwargs=net_policy_kwargs(net),
        buffer_size=5000,
        learning_starts=100,
        seed=0,
        manual_grad=manual,
    )
    m.learn(300)
    return m


@pytest.mark.parametrize("net", ["cnn", "fcnn"])
def test_manual_gradients_equal_autograd(net):
    m = trained(net)
    mq = ManualQNet(m.q_net)
    th.manual_seed(0)
    x = th.randn(64, 27)
    x[5, 3:6] = x[5, 6:9]  # two identical vehicles: tied maxima in the pool
    dq = th.randn(32, 6)
    q, cache = mq.forward(x)
    th.testing.assert_close(q, m.q_net(x).detach(), rtol=1e-5, atol=1e-6)
    grads = mq.backward(cache, dq)
    params = list(m.q_net.parameters())
    ref = th.autograd.grad((m.q_net(x[:32]) * dq).sum(), params)
    for g, r in zip(grads, ref, strict=True):
        th.testing.assert_close(g, r, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("net", ["cnn", "fcnn"])
def test_manual_update_equals_autograd_update(net):
    m = trained(net)
    assert m._m_online is not None
    auto = copy.deepcopy(m)
    auto._m_online = None  # the autograd path, from the same state
    for _ in range(5):
        rng = th.get_rng_state()
        m.train(1, 32)
        th.set_rng_state(rng)
        auto.train(1, 32)
    for p, q in zip(m.q_net.parameters(), auto.q_net.parameters(), strict=True):
        th.testing.assert_close(p, q, rtol=1e-4, atol=1e-6)
    for p, q in zip(m.q_net.parameters(), auto.q_net.parameters(), strict=True):
        s1, s2 = m.policy.optimizer.state[p], auto.policy.optimizer.state[q]
        th.testing.assert_close(s1["square_avg"], s2["square_avg"], rtol=1e-4, atol=1e-9)
        assert float(s1["step"]) == float(s2["step"]) == 205


def test_manual_path_survives_save_load_and_keeps_training(tmp_path):
    m = trained("cnn")
    m.save(tmp_path / "m.zip")
    loaded = DoubleDQN.load(tmp_path / "m.zip", env=StubTruckEnv("agent2"))
    assert loaded._m_online is not None
    sq = [loaded.policy.optimizer.state[p]["square_avg"].clone() for p in loaded.q_net.parameters()]
    for a, b in zip(
        sq, [m.policy.optimizer.state[p]["square_avg"] for p in m.q_net.parameters()], strict=True
    ):
        th.testing.assert_close(a, b)
    loaded.learn(200, reset_num_timesteps=False)  # a buffer-less resume still trains
    obs = np.random.default_rng(0).uniform(-1, 1, size=(20, 27)).astype(np.float32)
    assert loaded.greedy_actions(obs).shape == (20,)
    assert not all(
        th.equal(p, q) for p, q in zip(loaded.q_net.parameters(), m.q_net.parameters(), strict=True)
    )
