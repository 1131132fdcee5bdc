import copy
import os
import shutil

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure

from truck_lanes.agents import DoubleDQN, net_policy_kwargs
from truck_lanes.agents.manual import FusedUpdate, ManualQNet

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


def _same_state(a: DoubleDQN, b: DoubleDQN) -> None:
    for p, q in zip(a.q_net.parameters(), b.q_net.parameters(), strict=True):
        th.testing.assert_close(p, q, rtol=1e-5, atol=1e-7)
        s1, s2 = a.policy.optimizer.state[p], b.policy.optimizer.state[q]
        th.testing.assert_close(s1["square_avg"], s2["square_avg"], rtol=1e-5, atol=1e-10)
        assert float(s1["step"]) == float(s2["step"])


def _train_both(a: DoubleDQN, b: DoubleDQN, n: int) -> None:
    for _ in range(n):
        rng = th.get_rng_state()
        a.train(1, 32)
        th.set_rng_state(rng)
        b.train(1, 32)


def _fused_copy(m: DoubleDQN, *, compile: bool, max_grad_norm: float | None = None) -> DoubleDQN:
    f = copy.deepcopy(m)
    f.compile_update = True
    f.max_grad_norm = max_grad_norm
    if not compile:
        group = f.policy.optimizer.param_groups[0]
        assert f._m_online is not None
        f._fused = FusedUpdate(
            f._m_online.spec,
            [tuple(p.shape) for p in f.q_net.parameters()],
            gamma=f.gamma,
            alpha=group["alpha"],
            eps=group["eps"],
            max_grad_norm=max_grad_norm,
            compile=False,
        )
    return f


@pytest.mark.parametrize(("net", "max_grad_norm"), [("cnn", None), ("fcnn", None), ("cnn", 0.01)])
def test_fused_update_equals_manual_update(net, max_grad_norm):
    m = trained(net)
    m.max_grad_norm = max_grad_norm
    f = _fused_copy(m, compile=False, max_grad_norm=max_grad_norm)
    before = [p.detach().clone() for p in f.q_net.parameters()]
    _train_both(m, f, 5)
    assert f._fused is not None and not f._fused.compiled
    _same_state(m, f)
    assert all(not th.equal(p, q) for p, q in zip(before, f.q_net.parameters(), strict=True))
    assert f.logger.name_to_value["train/loss"] == pytest.approx(
        m.logger.name_to_value["train/loss"], rel=1e-5
    )


@pytest.mark.skipif(
    not (shutil.which(os.environ.get("CXX", "g++")) or shutil.which("c++")),
    reason="torch.compile needs a C++ compiler (without one, the fallback test applies)",
)
def test_compiled_update_equals_manual_update_and_survives_save_load(tmp_path):
    m = trained("cnn")
    c = _fused_copy(m, compile=True)
    _train_both(m, c, 4)
    assert c._fused is not None and c._fused.compiled  # it really ran compiled
    _same_state(m, c)
    c.save(tmp_path / "c.zip")
    loaded = DoubleDQN.load(tmp_path / "c.zip", env=StubTruckEnv("agent2"))
    assert loaded.compile_update
    loaded.replay_buffer = c.replay_buffer
    loaded.set_logger(configure(None, []))
    _train_both(m, loaded, 2)
    assert loaded._fused is not None and loaded._fused.compiled
    _same_state(m, loaded)


def test_a_failing_compiler_falls_back_to_the_same_update(caplog):
    m = trained("cnn")
    f = _fused_copy(m, compile=False)
    assert f._fused is not None

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler\nmore detail")

    f._fused._fn = broken
    f._fused.compiled = True
    with caplog.at_level("WARNING"):
        _train_both(m, f, 3)
    assert "torch.compile of the DQN update failed (RuntimeError: no C++ compiler)" in caplog.text
    assert not f._fused.compiled
    _same_state(m, f)


@pytest.mark.parametrize("compile_update", [False, True])
def test_a_deep_copied_model_still_learns(compile_update):
    # copy.deepcopy splits the parameters from the flat tensor the updates write to.
    m = trained("cnn")
    c = copy.deepcopy(m)
    c.compile_update = compile_update
    if compile_update:
        c = _fused_copy(c, compile=False)
    before = [p.detach().clone() for p in c.q_net.parameters()]
    _train_both(m, c, 3)
    assert all(not th.equal(p, q) for p, q in zip(before, c.q_net.parameters(), strict=True))
    _same_state(m, c)


def test_policy_mode_switch_is_skipped_only_when_already_there():
    m = trained("cnn")
    m.policy.set_training_mode(False)
    assert not m.policy.training and not m.q_net.training
    m.q_net.train(True)  # changed behind the policy's back
    m.policy.set_training_mode(False)
    assert not m.q_net.training
    m.policy.set_training_mode(True)
    assert m.policy.training and m.q_net.training and m.q_net.q_net.training


def test_the_greedy_action_computed_with_the_update_is_the_nets_and_expires():
    m = trained("cnn")
    f = _fused_copy(m, compile=False)
    rng = np.random.default_rng(1)
    f.exploration_rate = 0.0
    for _ in range(5):
        f._last_obs = rng.uniform(-1, 1, size=(1, 27)).astype(np.float32)
        f.train(1, 32)
        assert f._next_greedy is not None and f._next_greedy[0] is f._last_obs
        expected = f.greedy_actions(f._last_obs)
        np.testing.assert_array_equal(f._next_greedy[1], expected)
        np.testing.assert_array_equal(f._sample_action(0)[0], expected)
    # Parameters changed behind its back (as by set_parameters): the cache is not used.
    q = f.q_net.q_net[-1]
    with th.no_grad():
        q.bias.copy_(th.arange(6.0) * 100.0)  # makes action 5 the greedy one
    assert f._next_greedy[1][0] != 5 or f.greedy_actions(f._last_obs)[0] == 5
    np.testing.assert_array_equal(f._sample_action(0)[0], [5])
    # A new observation (a new env step) does not reuse it either.
    f._last_obs = f._last_obs.copy()
    np.testing.assert_array_equal(f._sample_action(0)[0], f.greedy_actions(f._last_obs))
