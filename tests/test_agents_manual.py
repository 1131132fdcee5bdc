import copy
import os
import shutil

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure

from truck_lanes.agents import DoubleDQN
from truck_lanes.agents.buffers import PaperReplayBuffer
from truck_lanes.agents.manual import ManualQNet
from truck_lanes.agents.per import PrioritizedReplayBufferSamples

from .fixtures import trained
from .stub_env import StubTruckEnv


def autograd_copy(m: DoubleDQN) -> DoubleDQN:
    """The same model and state on the reference engine (SB3's autograd)."""
    auto = copy.deepcopy(m)
    auto._engine = None
    return auto


HAS_CXX = bool(shutil.which(os.environ.get("CXX", "g++")) or shutil.which("c++"))
needs_cxx = pytest.mark.skipif(
    not HAS_CXX,
    reason="torch.compile needs a C++ compiler (without one, the fallback test applies)",
)


class WeightedBuffer(PaperReplayBuffer):
    """A stand-in for prioritized replay: uniform draws, given weights, updates recorded."""

    weight_of: staticmethod = staticmethod(lambda idx: th.ones(len(idx)))
    """(B,) int64 rows → (B,) importance-sampling weights."""

    def sample(self, batch_size, env=None):
        idx = self.sample_indices(batch_size)  # the draws of uniform sampling
        rows = [t.index_select(0, idx) for t in self.storage()]
        return PrioritizedReplayBufferSamples(
            *rows, weights=self.weight_of(idx), indices=idx.numpy()
        )

    def update_priorities(self, indices, td_abs):
        self.priority_updates.append((np.array(indices), th.as_tensor(td_abs).clone()))


def with_weights(m: DoubleDQN, weight_of=None) -> DoubleDQN:
    """A copy of ``m`` whose replay samples carry weights (default: all ones)."""
    w = copy.deepcopy(m)
    w.replay_buffer.__class__ = WeightedBuffer
    w.replay_buffer.priority_updates = []
    if weight_of is not None:
        w.replay_buffer.weight_of = staticmethod(weight_of)
    return w


def hand_weights(idx: th.Tensor) -> th.Tensor:
    return 0.25 + (idx % 7).float() / 4.0  # 0.25 … 1.75, uneven across the batch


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
    assert m._engine is not None
    auto = autograd_copy(m)
    _train_both(m, auto, 5)
    assert m._engine.fused is not None and auto._engine is None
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
    assert loaded._engine is not None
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


def _engine_copy(m: DoubleDQN, *, compile: bool) -> DoubleDQN:
    """The same model and state on the hand-written engine, compiled or not."""
    f = copy.deepcopy(m)
    f.compile_update = compile
    return f


@pytest.mark.parametrize(("net", "max_grad_norm"), [("cnn", None), ("fcnn", None), ("cnn", 0.01)])
def test_hand_written_update_equals_autograd_update(net, max_grad_norm):
    m = trained(net)
    m.max_grad_norm = max_grad_norm
    auto = autograd_copy(m)
    f = _engine_copy(m, compile=False)
    before = [p.detach().clone() for p in f.q_net.parameters()]
    _train_both(auto, f, 5)
    assert f._engine is not None and f._engine.fused is not None and not f._engine.compiled
    _same_state(auto, f)
    assert all(not th.equal(p, q) for p, q in zip(before, f.q_net.parameters(), strict=True))
    assert f.logger.name_to_value["train/loss"] == pytest.approx(
        auto.logger.name_to_value["train/loss"], rel=1e-5
    )


@needs_cxx
def test_compiled_update_equals_autograd_update_and_survives_save_load(tmp_path):
    t = trained("cnn")
    m, c = autograd_copy(t), _engine_copy(t, compile=True)
    _train_both(m, c, 4)
    assert c._engine is not None and c._engine.compiled  # it really ran compiled
    _same_state(m, c)
    c.save(tmp_path / "c.zip")
    loaded = DoubleDQN.load(tmp_path / "c.zip", env=StubTruckEnv("agent2"))
    assert loaded.compile_update
    loaded.replay_buffer = c.replay_buffer
    loaded.set_logger(configure(None, []))
    _train_both(m, loaded, 2)
    assert loaded._engine is not None and loaded._engine.compiled
    _same_state(m, loaded)


def test_a_failing_compiler_falls_back_to_the_same_update(caplog, monkeypatch):
    m = trained("cnn")
    auto = autograd_copy(m)

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler\nmore detail")

    monkeypatch.setattr(th, "compile", lambda fn, **kwargs: broken)
    f = _engine_copy(m, compile=True)
    with caplog.at_level("WARNING"):
        _train_both(auto, f, 3)
    assert "torch.compile of the DQN update failed (RuntimeError: no C++ compiler)" in caplog.text
    assert caplog.text.count("torch.compile of the DQN update failed") == 1  # once, not per step
    assert f._engine is not None and f._engine.fused is not None and not f._engine.compiled
    _same_state(auto, f)


def test_a_deep_copied_model_still_learns():
    # copy.deepcopy splits the parameters from the flat tensor the updates write to.
    m = trained("cnn")
    c = copy.deepcopy(m)
    auto = autograd_copy(m)
    before = [p.detach().clone() for p in c.q_net.parameters()]
    _train_both(auto, c, 3)
    assert all(not th.equal(p, q) for p, q in zip(before, c.q_net.parameters(), strict=True))
    _same_state(auto, c)


def test_policy_mode_switch_is_skipped_only_when_already_there():
    m = trained("cnn")
    m.policy.set_training_mode(False)
    assert not m.policy.training and not m.q_net.training
    m.q_net.train(True)  # changed behind the policy's back
    m.policy.set_training_mode(False)
    assert not m.q_net.training
    m.policy.set_training_mode(True)
    assert m.policy.training and m.q_net.training and m.q_net.q_net.training


def test_the_uncompiled_update_leaves_the_greedy_action_to_the_step_that_needs_it():
    f = trained("cnn")
    rng = np.random.default_rng(1)
    f.exploration_rate = 0.0
    for _ in range(3):
        f._last_obs = rng.uniform(-1, 1, size=(1, 27)).astype(np.float32)
        f.train(1, 32)
        assert f._engine._next_greedy is None  # no forward pass an exploring step would waste
        np.testing.assert_array_equal(f._sample_action(0)[0], f.greedy_actions(f._last_obs))


def test_the_greedy_action_computed_with_the_update_is_the_nets_and_expires(monkeypatch):
    f = trained("cnn")
    # The compiled engine's path (it computes the action with the update), without the wait
    # for a compile.
    monkeypatch.setattr(th, "compile", lambda fn, **kwargs: fn)
    f.compile_update = True
    assert f._engine.ready(f) and f._engine.compiled
    rng = np.random.default_rng(1)
    f.exploration_rate = 0.0
    for _ in range(5):
        f._last_obs = rng.uniform(-1, 1, size=(1, 27)).astype(np.float32)
        f.train(1, 32)
        cached = f._engine.greedy_action(f._last_obs)
        expected = f.greedy_actions(f._last_obs)
        assert cached is not None
        np.testing.assert_array_equal(cached, expected)
        np.testing.assert_array_equal(f._sample_action(0)[0], expected)
    # Parameters changed behind its back (as by set_parameters): the cache is not used.
    q = f.q_net.q_net[-1]
    with th.no_grad():
        q.bias.copy_(th.arange(6.0) * 100.0)  # makes action 5 the greedy one
    assert f._engine.greedy_action(f._last_obs) is None  # expired
    np.testing.assert_array_equal(f._sample_action(0)[0], [5])
    # A new observation (a new env step) does not reuse it either.
    f._last_obs = f._last_obs.copy()
    np.testing.assert_array_equal(f._sample_action(0)[0], f.greedy_actions(f._last_obs))


def test_the_uncompiled_engine_reads_each_flat_tensor_it_is_given():
    # Uncompiled, the engine keeps its per-parameter views of a flat tensor between updates;
    # they must be the views of the tensor passed in, not of the one seen before.
    m = trained("cnn")
    assert m._engine is not None and m._engine.ready(m)
    engine = m._engine.fused
    assert engine is not None and not engine.compiled
    storage, idx = m.replay_buffer.storage(), m.replay_buffer.sample_indices(32)
    act = th.zeros((1, 27))

    def update(eng, flat):
        state = (th.ones_like(flat), [th.zeros(()) for _ in eng.shapes])
        out = eng(
            flat,
            state[0],
            m._engine.target.flat,
            storage,
            idx,
            None,
            th.tensor(1e-3),
            state[1],
            act,
        )
        return out[0].item(), flat

    a, b = m._engine.flat.flat.clone(), m._engine.flat.flat.clone() * 1.5
    b_fresh = b.clone()
    loss_a, _ = update(engine, a)
    loss_b, b_after = update(engine, b)  # after the engine has seen a
    loss_b_fresh, b_fresh_after = update(copy.deepcopy(engine), b_fresh)  # an empty cache
    assert loss_a != loss_b
    assert loss_b == loss_b_fresh
    assert th.equal(b_after, b_fresh_after)


# ----------------------------------------------------------------- weighted replay (PER)


@pytest.mark.parametrize("engine", ["autograd", "hand-written"])
def test_weights_of_one_give_exactly_the_uniform_update(engine):
    m = trained("cnn")
    if engine == "autograd":
        m = autograd_copy(m)
    w = with_weights(m)
    _train_both(m, w, 5)
    for p, q in zip(m.q_net.parameters(), w.q_net.parameters(), strict=True):
        assert th.equal(p, q)
        s1, s2 = m.policy.optimizer.state[p], w.policy.optimizer.state[q]
        assert th.equal(s1["square_avg"], s2["square_avg"])
    assert w.logger.name_to_value["train/loss"] == pytest.approx(
        m.logger.name_to_value["train/loss"], rel=1e-6
    )
    assert len(w.replay_buffer.priority_updates) == 5


def _weighted_engines_agree(compile: bool) -> None:
    m = trained("cnn")
    auto = with_weights(autograd_copy(m), hand_weights)
    hand = with_weights(_engine_copy(m, compile=compile), hand_weights)
    uniform = autograd_copy(m)
    for _ in range(4):
        rng = th.get_rng_state()
        auto.train(1, 32)
        th.set_rng_state(rng)
        hand.train(1, 32)
        th.set_rng_state(rng)
        uniform.train(1, 32)
    assert hand._engine is not None and hand._engine.compiled == compile
    _same_state(auto, hand)
    assert hand.logger.name_to_value["train/loss"] == pytest.approx(
        auto.logger.name_to_value["train/loss"], rel=1e-5
    )
    for (i1, d1), (i2, d2) in zip(
        auto.replay_buffer.priority_updates, hand.replay_buffer.priority_updates, strict=True
    ):
        np.testing.assert_array_equal(i1, i2)
        th.testing.assert_close(d1, d2, rtol=1e-5, atol=1e-6)
    # The weights change the update: it is not the uniform one.
    assert not all(
        th.allclose(p, q, rtol=1e-6, atol=0)
        for p, q in zip(auto.q_net.parameters(), uniform.q_net.parameters(), strict=True)
    )


def test_a_weighted_loss_gives_the_same_update_in_both_engines():
    _weighted_engines_agree(compile=False)


@needs_cxx
def test_a_weighted_loss_gives_the_same_update_compiled():
    _weighted_engines_agree(compile=True)


@pytest.mark.parametrize("engine", ["autograd", "hand-written"])
def test_td_errors_handed_to_the_buffer_are_the_hand_computed_ones(engine):
    m = trained("cnn")
    w = with_weights(autograd_copy(m) if engine == "autograd" else m, hand_weights)
    buf = w.replay_buffer
    th.manual_seed(3)
    idx = buf.sample_indices(32)
    buf.rewards[idx[:8].numpy(), 0] += 3.0  # errors beyond 1: both branches of the Huber loss
    obs, act, nxt, done, rew = (t.index_select(0, idx) for t in buf.storage())
    with th.no_grad():
        a_star = w.q_net(nxt).argmax(1, keepdim=True)
        y = rew + 0.99 * (1 - done) * w.q_net_target(nxt).gather(1, a_star)
        td = w.q_net(obs).gather(1, act) - y
    weights = hand_weights(idx).view(-1, 1)
    huber = th.where(td.abs() <= 1, 0.5 * td**2, td.abs() - 0.5)
    th.manual_seed(3)
    w.train(1, 32)
    (indices, td_abs) = buf.priority_updates[-1]
    np.testing.assert_array_equal(indices, idx.numpy())
    assert td_abs.shape == (32,) and not td_abs.requires_grad
    th.testing.assert_close(td_abs, td.abs().view(-1), rtol=1e-5, atol=1e-6)
    assert td.abs().max() > 1 > td.abs().min()
    assert w.logger.name_to_value["train/loss"] == pytest.approx(
        float((weights * huber).mean()), rel=1e-5
    )
