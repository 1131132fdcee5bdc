import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import NStepReplayBuffer
from torch.nn import functional as F

from truck_lanes.agents import DoubleDQN, net_policy_kwargs
from truck_lanes.agents.config import RunConfig, TrainConfig
from truck_lanes.agents.training import make_model

from .stub_env import StubTruckEnv


def make(net="cnn", **kw) -> DoubleDQN:
    """A model on the hand-written engine, uncompiled (the same function training compiles)."""
    kw.setdefault("buffer_size", 5000)
    kw.setdefault("seed", 0)
    kw.setdefault("compile_update", False)
    return DoubleDQN(env=StubTruckEnv("agent2"), policy_kwargs=net_policy_kwargs(net), **kw)


def test_double_q_target_hand_computed():
    rewards = th.tensor([[1.0], [0.5], [-10.0]])
    dones = th.tensor([[0.0], [0.0], [1.0]])
    q_online = th.tensor([[1.0, 3.0, 2.0], [5.0, 0.0, 1.0], [0.0, 0.0, 9.0]])
    q_target = th.tensor([[10.0, 20.0, 30.0], [7.0, 8.0, 9.0], [1.0, 2.0, 3.0]])
    y = DoubleDQN.double_q_target(rewards, dones, 0.99, q_online, q_target)
    # argmax online = (1, 0, 2), evaluated by the target net: (20, 7, 3); crash: no bootstrap.
    th.testing.assert_close(y, th.tensor([[1 + 0.99 * 20], [0.5 + 0.99 * 7], [-10.0]]))
    # SB3's DQN target would be max over the target net instead: 30.7 and 9.41.
    assert y[0, 0] != 1 + 0.99 * 30


@pytest.mark.parametrize("net", ["cnn", "fcnn"])
def test_loss_is_huber_on_double_q_targets_with_or_without_cat_forward(net):
    m = make(net, learning_starts=100)
    m.learn(300)
    th.manual_seed(5)
    batch = m.replay_buffer.sample_tensors(32)
    obs, act, nxt, done, rew = batch
    with th.no_grad():
        a_star = m.q_net(nxt).argmax(1, keepdim=True)
        y = rew + 0.99 * (1 - done) * m.q_net_target(nxt).gather(1, a_star)
    q = m.q_net(obs).gather(1, act)
    td = (q - y).detach()
    expected = th.where(td.abs() <= 1, 0.5 * td**2, td.abs() - 0.5).mean()
    grads = []
    for cat in (True, False):
        m._cat_next_obs = cat
        loss, td_abs = m._loss(batch)
        th.testing.assert_close(loss, expected)
        th.testing.assert_close(td_abs, td.abs().view(-1))
        m.policy.optimizer.zero_grad()
        loss.backward()
        grads.append([p.grad.clone() for p in m.q_net.parameters()])
    for g1, g2 in zip(*grads, strict=True):
        th.testing.assert_close(g1, g2, rtol=1e-5, atol=1e-7)
    th.testing.assert_close(F.smooth_l1_loss(q, y, beta=1.0), expected)
    # Weighted per sample (prioritized replay): mean_i w_i·Huber(δ_i).
    w = th.linspace(0.1, 1.0, 32)
    loss, _ = m._loss(batch, w)
    huber = th.where(td.abs() <= 1, 0.5 * td**2, td.abs() - 0.5).view(-1)
    th.testing.assert_close(loss, (w * huber).mean())


def test_train_step_is_one_plain_rmsprop_step_without_clipping():
    m = make("cnn", learning_starts=100)
    m.learn(200)
    opt = m.policy.optimizer
    assert isinstance(opt, th.optim.RMSprop) and m.max_grad_norm is None
    g = opt.param_groups[0]
    assert (g["lr"], g["alpha"], g["eps"], g["momentum"], g["centered"]) == (
        2.5e-4,
        0.9,
        1e-7,
        0,
        False,
    )
    # Reproduce one update by hand: v = 0.9 v + 0.1 g², p -= lr·g / (sqrt(v) + eps).
    before = [p.detach().clone() for p in m.q_net.parameters()]
    v_before = [opt.state[p]["square_avg"].clone() for p in m.q_net.parameters()]
    rng = th.get_rng_state()
    batch = m.replay_buffer.sample_tensors(32)
    loss, _ = m._loss(batch)
    grads = th.autograd.grad(loss, list(m.q_net.parameters()))
    th.set_rng_state(rng)
    m.train(gradient_steps=1, batch_size=32)
    for p, p0, v0, gr in zip(m.q_net.parameters(), before, v_before, grads, strict=True):
        v = 0.9 * v0 + 0.1 * gr**2
        th.testing.assert_close(
            p.detach(), p0 - 2.5e-4 * gr / (v.sqrt() + 1e-7), rtol=1e-5, atol=1e-8
        )


def test_epsilon_decays_over_absolute_steps_whatever_the_run_length():
    m = make(exploration_steps=1000, learning_starts=10_000)
    assert m.epsilon_at(0) == 1.0
    assert m.epsilon_at(500) == pytest.approx(0.55)
    assert m.epsilon_at(1000) == pytest.approx(0.1)
    assert m.epsilon_at(10**7) == pytest.approx(0.1)
    m.learn(300)
    assert m.exploration_rate == pytest.approx(m.epsilon_at(300))
    m.learn(200, reset_num_timesteps=False)  # a "resumed" call with a short total
    assert m.num_timesteps == 500 and m.exploration_rate == pytest.approx(0.55)


def test_target_net_is_copied_every_interval():
    m = make(learning_starts=50, target_update_interval=100)
    copies = []
    original = m.update_target

    def spy():
        original()
        copies.append(m.num_timesteps)
        assert all(
            th.equal(p, q)
            for p, q in zip(m.q_net.parameters(), m.q_net_target.parameters(), strict=True)
        )

    m.update_target = spy
    m.learn(350)
    assert copies == [100, 200, 300]
    # Between copies the online net moves on and the target does not.
    assert not all(
        th.equal(p, q)
        for p, q in zip(m.q_net.parameters(), m.q_net_target.parameters(), strict=True)
    )


def test_greedy_path_equals_sb3_predict():
    m = make(learning_starts=50)
    m.learn(200)
    obs = np.random.default_rng(0).uniform(-1, 1, size=(50, 27)).astype(np.float32)
    sb3, _ = DQN.predict(m, obs, deterministic=True)
    assert np.array_equal(m.greedy_actions(obs), sb3)


def test_save_load_round_trip_gives_same_actions(tmp_path):
    m = make(learning_starts=50, exploration_steps=777)
    m.learn(300)
    m.save(tmp_path / "m.zip")
    loaded = DoubleDQN.load(tmp_path / "m.zip")
    assert type(loaded) is DoubleDQN
    assert loaded.exploration_steps == 777 and loaded.max_grad_norm is None
    assert loaded.replay_buffer_kwargs["drop_last_transition"] is True
    obs = np.random.default_rng(1).uniform(-1, 1, size=(200, 27)).astype(np.float32)
    assert np.array_equal(loaded.greedy_actions(obs), m.greedy_actions(obs))
    for p, q in zip(
        m.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True
    ):
        assert th.equal(p, q)


@pytest.mark.parametrize(
    "engine", ["autograd", "hand-written", "hand-written, compile_update=True (compiler stubbed)"]
)
def test_n_updates_counts_every_gradient_step(engine, monkeypatch):
    if engine == "autograd":
        m = make(learning_starts=100, manual_grad=False)
    elif engine == "hand-written":
        m = make(learning_starts=100)
    else:  # the path of real runs, without the wait for a compile
        monkeypatch.setattr(th, "compile", lambda fn, **kwargs: fn)
        m = make(learning_starts=100, compile_update=True)
    m.learn(300)  # updates after steps 101…300
    assert m._n_updates == 200
    assert m.logger.name_to_value["train/n_updates"] == 200
    m.train(gradient_steps=3, batch_size=32)
    assert m._n_updates == 203


@pytest.mark.parametrize(
    "kwargs",
    [{"n_steps": 3}, {"n_steps": 0}, {"replay_buffer_class": NStepReplayBuffer}],
)
def test_n_step_returns_are_rejected(kwargs):
    with pytest.raises(ValueError, match=r"n_steps=.*1-step updates only"):
        make(**kwargs)


def test_the_class_and_the_cli_model_take_the_papers_values_from_one_source():
    t = TrainConfig()
    # The paper's Table II (Hoel et al. 2018), as TrainConfig's defaults hold them.
    paper = (2.5e-4, 0.9, 1e-7, 0.99, 500_000, 50_000, 32, 30_000, 1, 1, 1.0, 0.1, 500_000, None)
    assert (
        t.learning_rate,
        t.rmsprop_alpha,
        t.rmsprop_eps,
        t.gamma,
        t.buffer_size,
        t.learning_starts,
        t.batch_size,
        t.target_update_interval,
        t.train_freq,
        t.gradient_steps,
        t.exploration_initial_eps,
        t.exploration_final_eps,
        t.exploration_steps,
        t.max_grad_norm,
    ) == paper
    by_class = DoubleDQN(env=StubTruckEnv("agent2"), policy_kwargs=net_policy_kwargs("cnn"))
    by_cli = make_model(RunConfig(), StubTruckEnv("agent2"))
    for m in (by_class, by_cli):
        assert (
            m.learning_rate,
            m.buffer_size,
            m.learning_starts,
            m.batch_size,
            m.gamma,
            m.target_update_interval,
            m.train_freq.frequency,
            m.gradient_steps,
            m.exploration_steps,
            m.exploration_initial_eps,
            m.exploration_final_eps,
            m.max_grad_norm,
            m.drop_last_transition,
            m.compile_update,
        ) == (
            t.learning_rate,
            t.buffer_size,
            t.learning_starts,
            t.batch_size,
            t.gamma,
            t.target_update_interval,
            t.train_freq,
            t.gradient_steps,
            t.exploration_steps,
            t.exploration_initial_eps,
            t.exploration_final_eps,
            t.max_grad_norm,
            t.drop_last_transition,
            t.compile_update,
        )
        opt = m.policy.optimizer
        group = opt.param_groups[0]
        assert type(opt) is th.optim.RMSprop
        assert (group["alpha"], group["eps"]) == (t.rmsprop_alpha, t.rmsprop_eps)
        # Training runs the compiled hand-written update (built here, compiled at first use).
        assert m._engine is not None and m._engine.ready(m)
        assert m._engine.fused is not None and m._engine.fused.compile_requested


def test_make_model_takes_the_optimizer_settings_from_the_config():
    cfg = RunConfig(train=TrainConfig(rmsprop_alpha=0.8, rmsprop_eps=1e-5, buffer_size=1000))
    group = make_model(cfg, StubTruckEnv("agent2")).policy.optimizer.param_groups[0]
    assert (group["alpha"], group["eps"]) == (0.8, 1e-5)
