import copy
import functools
import inspect

import numpy as np
import pandas as pd
import pytest
import torch as th
from stable_baselines3.dqn.policies import QNetwork

from truck_lanes.agents import DoubleDQN, net_policy_kwargs
from truck_lanes.agents.config import (
    AlgoConfig,
    NetConfig,
    ReplayConfig,
    RunConfig,
    TrainConfig,
)
from truck_lanes.agents.ensemble import EnsembleDQN, MaskedReplayBuffer
from truck_lanes.agents.manual import FusedUpdate, HandWrittenEngine
from truck_lanes.agents.policy import UncertaintyPolicy, cv_rule, load_policy
from truck_lanes.agents.training import make_model

from .stub_env import StubTruckEnv


@functools.cache
def _trained(net: str, k: int, beta: float) -> EnsembleDQN:
    m = EnsembleDQN(
        env=StubTruckEnv("agent2"),
        policy_kwargs=net_policy_kwargs(net),
        buffer_size=5000,
        learning_starts=100,
        seed=0,
        n_members=k,
        prior_scale=beta,
        compile_update=False,
    )
    m.learn(300 if net == "cnn" else 130)  # the FCNN's updates are 70x the CNN's work
    return m


def trained(net: str = "cnn", k: int = 10, beta: float = 3.0) -> EnsembleDQN:
    """An ensemble past 200 updates (uncompiled), a fresh copy per call."""
    return copy.deepcopy(_trained(net, k, beta))


def _state(m: EnsembleDQN) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
    e = m._engine
    assert e is not None and e.ready(m) and e.prior is not None
    return e.flat.flat.clone(), e.flat.square_avg.clone(), e.target.flat, e.prior.flat


def _fused(m: EnsembleDQN) -> FusedUpdate:
    assert m._engine is not None and m._engine.fused is not None
    return m._engine.fused


def ensemble_update(m: EnsembleDQN, idx: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """One update of all members on ``idx`` (K, B), on copies: (flat, square_avg, loss)."""
    flat, sq, target, prior = _state(m)
    steps = [th.zeros(()) for _ in m._engine.flat.params]  # type: ignore[union-attr]
    lr = th.tensor(m.policy.optimizer.param_groups[0]["lr"])
    storage = m.replay_buffer.storage()  # type: ignore[union-attr]
    loss, _, _ = _fused(m)(flat, sq, target, storage, idx, None, lr, steps, None, prior)
    return flat, sq, loss


def single_update(m: EnsembleDQN, k: int, idx: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """Member k alone as one network (no member axis), on rows ``idx`` (B,)."""
    flat, sq, target, prior = _state(m)
    fused = copy.copy(_fused(m))
    fused._view_cache = {}
    steps = [th.zeros(())]
    lr = th.tensor(m.policy.optimizer.param_groups[0]["lr"])
    storage = m.replay_buffer.storage()  # type: ignore[union-attr]
    f, s = flat[k].clone(), sq[k].clone()
    loss, _, _ = fused(f, s, target[k], storage, idx, None, lr, steps, None, prior[k])
    return f, s, loss


@pytest.mark.parametrize(("net", "k"), [("cnn", 10), ("fcnn", 3)])
def test_each_members_update_equals_the_single_network_update_on_its_batch(net, k):
    m = trained(net, k)
    idx = m.replay_buffer.sample_member_indices(32)
    flat, sq, loss = ensemble_update(m, idx)
    before = _state(m)[0]
    for k in range(m.n_members):
        f, s, lk = single_update(m, k, idx[k])
        assert not th.equal(f, before[k])  # it did update
        th.testing.assert_close(flat[k], f, rtol=1e-5, atol=1e-7)
        th.testing.assert_close(sq[k], s, rtol=1e-5, atol=1e-10)
        th.testing.assert_close(loss[k], lk, rtol=1e-5, atol=1e-7)


def test_a_member_axis_of_one_is_the_doubledqn_update():
    # K = 1 stacked is DoubleDQN's own update (one copy of the math): the same numbers.
    d = DoubleDQN(
        env=StubTruckEnv("agent2"),
        policy_kwargs=net_policy_kwargs("cnn"),
        buffer_size=5000,
        learning_starts=100,
        seed=0,
        compile_update=False,
    )
    d.learn(300)
    e = d._engine
    assert e is not None and e.ready(d) and e.fused is not None
    storage = d.replay_buffer.storage()
    idx = d.replay_buffer.sample_indices(32)
    lr = th.tensor(2.5e-4)
    f1, s1 = e.flat.flat.clone(), e.flat.square_avg.clone()
    loss1, td1, _ = e.fused(f1, s1, e.target.flat, storage, idx, None, lr, [th.zeros(())], None)
    fk, sk = e.flat.flat.clone()[None], e.flat.square_avg.clone()[None]
    lossk, tdk, _ = e.fused(
        fk, sk, e.target.flat[None], storage, idx[None], None, lr, [th.zeros(())], None
    )
    th.testing.assert_close(fk[0], f1, rtol=1e-6, atol=1e-8)
    th.testing.assert_close(sk[0], s1, rtol=1e-6, atol=1e-12)
    th.testing.assert_close(lossk[0], loss1)
    th.testing.assert_close(tdk[0], td1)


def test_a_members_update_equals_autograd_on_f_plus_beta_prior():
    # An independent reference for one member: SB3's QNetwork with autograd and torch's
    # RMSprop, on Q = f + β·p with the member's own batch, target and prior.
    m = trained("cnn", beta=3.0)
    k = 3
    idx = m.replay_buffer.sample_member_indices(32)
    flat, _, loss = ensemble_update(m, idx)
    e = m._engine
    assert e is not None

    def net_of(stacked: list[th.Tensor]) -> QNetwork:
        template = DoubleDQN(env=StubTruckEnv("agent2"), policy_kwargs=net_policy_kwargs("cnn"))
        net = template.q_net
        with th.no_grad():
            for p, s in zip(net.parameters(), stacked, strict=True):
                p.copy_(s[k])
        return net

    f = net_of(e.flat.params)
    f_target = net_of(e.target.params)
    prior = net_of(e.prior.params)  # type: ignore[union-attr]
    obs, act, nxt, done, rew = (t.index_select(0, idx[k]) for t in m.replay_buffer.storage())
    beta = m.prior_scale
    with th.no_grad():
        a_star = (f(nxt) + beta * prior(nxt)).argmax(1, keepdim=True)
        y = rew + 0.99 * (1 - done) * (f_target(nxt) + beta * prior(nxt)).gather(1, a_star)
    q = (f(obs) + beta * prior(obs).detach()).gather(1, act)
    ref_loss = th.nn.functional.smooth_l1_loss(q, y)
    opt = th.optim.RMSprop(f.parameters(), lr=2.5e-4, alpha=0.9, eps=1e-7)
    sq = _state(m)[1][k]  # the member's RMSprop averages before the update
    offset = 0
    for p in f.parameters():
        n = p.numel()
        opt.state[p] = {"step": th.tensor(0.0), "square_avg": sq[offset : offset + n].view_as(p)}
        offset += n
    opt.zero_grad()
    ref_loss.backward()
    opt.step()
    th.testing.assert_close(loss[k], ref_loss.detach(), rtol=1e-5, atol=1e-7)
    expected = th.cat([p.detach().reshape(-1) for p in f.parameters()])
    th.testing.assert_close(flat[k], expected, rtol=1e-5, atol=1e-7)


def test_members_are_independent_bit_for_bit():
    m = trained("cnn")
    idx = m.replay_buffer.sample_member_indices(32)
    a, sa, _ = ensemble_update(m, idx)
    other = idx.clone()
    j = 4
    other[j] = m.replay_buffer.sample_member_indices(32)[j]
    assert not th.equal(other[j], idx[j])
    b, sb, _ = ensemble_update(m, other)
    for i in range(m.n_members):
        if i != j:
            assert th.equal(a[i], b[i]) and th.equal(sa[i], sb[i])
    assert not th.equal(a[j], b[j])


def test_priors_never_change_and_survive_save_load(tmp_path):
    m = trained("cnn")
    prior = [p.detach().clone() for p in m.policy.prior.parameters()]
    online = [p.detach().clone() for p in m.q_net.parameters()]
    assert not any(p.requires_grad for p in m.policy.prior.parameters())
    m.learn(200, reset_num_timesteps=False)
    assert all(th.equal(a, b) for a, b in zip(prior, m.policy.prior.parameters(), strict=True))
    assert not any(th.equal(a, b) for a, b in zip(online, m.q_net.parameters(), strict=True))
    m.update_target()  # the target copy touches the trainable parts only
    assert all(th.equal(a, b) for a, b in zip(prior, m.policy.prior.parameters(), strict=True))
    m.save(tmp_path / "e.zip")
    loaded = EnsembleDQN.load(tmp_path / "e.zip", env=StubTruckEnv("agent2"))
    assert all(th.equal(a, b) for a, b in zip(prior, loaded.policy.prior.parameters(), strict=True))
    x = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (50, 27)), dtype=th.float32)
    th.testing.assert_close(loaded.member_q_values(x), m.member_q_values(x), rtol=0, atol=0)
    assert loaded.n_members == 10 and loaded.prior_scale == 3.0
    # The evaluation loader finds the ensemble in the zip by itself.
    policy = load_policy(tmp_path / "e.zip")
    th.testing.assert_close(policy.model.q_values(x), m.member_q_values(x).mean(0))


def test_q_is_f_plus_beta_prior_and_the_mean_decides():
    m = trained("cnn", beta=3.0)
    x = th.as_tensor(np.random.default_rng(1).uniform(-1, 1, (20, 27)), dtype=th.float32)
    qk = m.member_q_values(x)
    with th.no_grad():
        expected = m.q_net(x) + 3.0 * m.policy.prior(x)
    th.testing.assert_close(qk, expected, rtol=1e-5, atol=1e-5)
    assert qk.shape == (10, 20, 6)
    np.testing.assert_array_equal(m.predict(x.numpy(), deterministic=True)[0], qk.mean(0).argmax(1))


def test_the_mask_gives_each_member_about_half_and_samples_within_it():
    env = StubTruckEnv("agent2")
    buf = MaskedReplayBuffer(5000, env.observation_space, env.action_space, n_members=10)
    np.random.seed(0)  # noqa: NPY002 (the buffer draws from SB3's generator)
    obs = np.zeros((1, 27), dtype=np.float32)
    for t in range(3000):
        ended = t % 40 == 39  # every 40th transition is a successful end: dropped
        info = {"TimeLimit.truncated": ended}
        buf.add(obs, obs, np.array([[0]]), np.array([1.0]), np.array([ended]), [info])
    n = buf.size()
    assert n == 3000 - 75 and buf.n_dropped == 75
    share = buf.member_sizes() / n
    # Binomial(2,925, 0.5): 5 standard deviations is about ±0.046.
    assert np.all(np.abs(share - 0.5) < 0.05)
    idx = buf.sample_member_indices(64)
    assert idx.shape == (10, 64) and int(idx.max()) < n
    for k in range(10):
        assert buf.masks[idx[k].numpy(), k].all()
    # Members see different transitions.
    assert not np.array_equal(buf.masks[:n, 0], buf.masks[:n, 1])


def test_one_member_acts_per_episode_greedily_without_epsilon():
    m = trained("cnn")
    assert m.exploration_rate == 0.0
    seen = []
    orig = m._store_transition

    def spy(buffer, action, new_obs, reward, dones, infos):
        seen.append((m.active_member, bool(dones[0]), int(action[0]), m._last_obs.copy()))
        orig(buffer, action, new_obs, reward, dones, infos)

    m._store_transition = spy  # type: ignore[method-assign]
    m.learn(160, reset_num_timesteps=False)
    episodes: list[set[int]] = [set()]
    for member, done, _, _ in seen:
        episodes[-1].add(member)
        if done:
            episodes.append(set())
    assert all(len(e) <= 1 for e in episodes)  # one member per episode
    assert len(set().union(*episodes)) > 1  # drawn anew
    # The action is the acting member's greedy one.
    obs = np.random.default_rng(2).uniform(-1, 1, (1, 27)).astype(np.float32)
    m._last_obs = obs  # type: ignore[assignment]
    q = m.member_q_values(obs)[:, 0]
    members = [j for j in range(10) if q[j].argmax() != q.mean(0).argmax()] or [0]
    for j in (0, members[0]):
        m.active_member = j
        assert m._sample_action(0)[0][0] == int(q[j].argmax())


def test_cv_rule_on_hand_built_q_values():
    # Three members, three actions: c_v = std/|mean| per action (population std).
    q = np.array(
        [
            # state 0: action 0 best but uncertain; action 1 certain (c_v 0.01); action 2 low
            [[12.0, 10.1, 1.0], [8.0, 9.9, 1.0], [10.0, 10.0, 1.0]],
        ]
    )
    q = q.transpose(1, 0, 2)  # (K=3, B=1, A=3)
    actions, fallback, cv = cv_rule(q, threshold=0.02)
    np.testing.assert_allclose(cv[0, 0], np.std([12, 8, 10]) / 10)
    assert cv[0, 0] > 0.02 >= cv[0, 1]
    assert actions[0] == 1 and not fallback[0]  # the best action under the threshold
    actions, fallback, _ = cv_rule(q, threshold=0.5)
    assert actions[0] == 0 and not fallback[0]  # everything passes: the highest mean
    actions, fallback, _ = cv_rule(q, threshold=0.001)
    assert actions[0] == 2 and not fallback[0]  # the only certain action, though the lowest
    q[:, :, 2] = [[0.5], [1.0], [1.5]]  # now no action is certain
    actions, fallback, _ = cv_rule(q, threshold=0.001)
    assert fallback[0] and actions[0] == 0  # the fallback, reported on the highest mean


def test_cv_rule_falls_back_only_when_no_action_passes():
    q = np.stack(
        [
            np.array([[10.0, 5.0], [-4.0, 2.0], [0.0, 0.0]]),
            np.array([[11.0, 5.5], [-4.1, 2.0], [0.0, 0.0]]),
        ]
    )  # (K=2, B=3, A=2)
    actions, fallback, cv = cv_rule(q, threshold=0.05)
    # State 0: both c_v ≈ 0.048: the highest mean (action 0).
    assert actions[0] == 0 and not fallback[0]
    # State 1: |mean| counts (negative Q): action 0 c_v 0.012, action 1 c_v 0: best = 1.
    assert actions[1] == 1 and not fallback[1]
    # State 2: mean 0: c_v is undefined, treated as infinitely uncertain: fallback.
    assert fallback[2] and np.isinf(cv[2]).all()


def test_cv_policy_uses_the_idm_fallback_and_counts_it():
    import truck_lanes  # noqa: F401
    from truck_lanes.envs.evaluation import evaluate

    m = trained("cnn")
    never = UncertaintyPolicy(m, "cv", threshold=1e-9)  # every decision falls back
    res = evaluate(never, "highway", 5)
    assert (never.fallbacks > 0).all() and never.fallbacks.sum() == res.episodes.steps
    # Agent2's fallback is always an in-lane action (keep, brake2, brake9, accel2).
    assert res.action_shares["left"] == res.action_shares["right"] == 0.0
    always = UncertaintyPolicy(m, "cv", threshold=1e9)  # never falls back
    mean = UncertaintyPolicy(m, "mean")
    a, b = evaluate(always, "highway", 5), evaluate(mean, "highway", 5)
    assert always.fallbacks.sum() == 0
    np.testing.assert_array_equal(a.pi, b.pi)
    assert (mean.max_cv > 0).all()


def test_bad_ensemble_settings_are_refused_with_the_field_named(tmp_path):
    with pytest.raises(ValueError, match=r"algo\.n_members=1"):
        AlgoConfig(name="ensemble", n_members=1)
    with pytest.raises(ValueError, match=r"algo\.prior_scale=-1"):
        AlgoConfig(name="ensemble", prior_scale=-1.0)
    with pytest.raises(ValueError, match=r"algo\.name='bagging' is not allowed"):
        AlgoConfig(name="bagging")
    with pytest.raises(ValueError, match="replay='per' with algo=ensemble"):
        RunConfig(algo=AlgoConfig(name="ensemble"), replay=ReplayConfig(name="per"))
    with pytest.raises(ValueError, match="uncertainty='median' is not allowed"):
        UncertaintyPolicy(trained("cnn"), "median")
    with pytest.raises(ValueError, match=r"threshold=0\.0 is out of range"):
        UncertaintyPolicy(trained("cnn"), "cv", threshold=0.0)
    with pytest.raises(ValueError, match="needs an ensemble model"):
        d = DoubleDQN(env=StubTruckEnv("agent2"), buffer_size=100)
        d.save(tmp_path / "d.zip")
        load_policy(tmp_path / "d.zip", uncertainty="cv")


def test_make_model_builds_the_ensemble_from_the_config():
    cfg = RunConfig(
        algo=AlgoConfig(name="ensemble", n_members=3, prior_scale=2.0),
        train=TrainConfig(buffer_size=1000, exploration_initial_eps=0.0, exploration_final_eps=0.0),
    )
    m = make_model(cfg, StubTruckEnv("agent2"))
    assert isinstance(m, EnsembleDQN) and (m.n_members, m.prior_scale) == (3, 2.0)
    assert isinstance(m._engine, HandWrittenEngine) and m._engine.members == 3
    assert m.policy.optimizer.param_groups[0]["alpha"] == cfg.train.rmsprop_alpha


def test_every_train_field_is_an_argument_of_the_algorithm():
    accepted = inspect.signature(DoubleDQN.__init__).parameters
    kwargs = TrainConfig().algorithm_kwargs()
    assert kwargs and all(name in accepted for name in kwargs)
    # Every field reaches the model, the optimizer or the run, none is forgotten.
    fields = set(inspect.signature(TrainConfig).parameters)
    assert fields == set(kwargs) | set(TrainConfig.RUN_ONLY) | set(TrainConfig.OPTIMIZER)


def test_evaluate_cli_writes_fallbacks_and_max_cv_per_episode(tmp_path):
    from truck_lanes.evaluate import EvaluateConfig, run

    m = trained("cnn")
    path = tmp_path / "ensemble.zip"
    m.save(path)
    cfg = EvaluateConfig(
        policy=str(path),
        env="highway",
        n_episodes=6,
        out_dir=str(tmp_path),
        progress=False,
        uncertainty="cv",
        threshold=1e-9,  # every decision falls back
    )
    result = run(cfg)
    summary = next(tmp_path.glob("eval_*_cv1e-09_highway.csv"))
    episodes = pd.read_csv(summary.with_name(summary.stem + "_episodes.csv"))
    assert len(episodes) == 6 and (episodes["fallbacks"] > 0).all()
    assert episodes["fallbacks"].sum() == result.episodes.steps
    assert (episodes["max_cv"] > 0).all()
    row = pd.read_csv(summary).iloc[0]
    assert row["uncertainty"] == "cv" and row["episodes_with_fallback"] == 1.0
    with pytest.raises(ValueError, match="needs an ensemble model"):
        run(EvaluateConfig(policy="stay", uncertainty="cv", out_dir=str(tmp_path)))


def test_a_rendered_episode_carries_cv_per_decision():
    from truck_lanes.render import record_episode

    policy = UncertaintyPolicy(trained("cnn"), "cv", threshold=0.05)
    _, summary = record_episode("highway", policy, seed=3, max_steps=4)
    assert len(summary.infos) == summary.steps == 4
    for info in summary.infos:
        assert info["cv"] >= 0 and isinstance(info["fallback"], bool)
        assert "distance" in info  # the env's own info is kept


LEARN_MARGIN_CF = 0.3
LEARN_MARGIN_PI = 0.2


@pytest.mark.slow
def test_an_ensemble_learns_the_highway(tmp_path):
    # Agent2-CNN, K = 10, on a compressed schedule (docs/ensemble.md, "A short learning
    # check"): the mean-Q policy's collision-free share and p̃ rise well above the first
    # evaluation's (the committed run: 0.226 → 0.900 and 0.517 → 0.971; about 30 min on a
    # loaded 2-core machine).
    from truck_lanes.agents.config import EvalConfig
    from truck_lanes.agents.training import train_run

    cfg = RunConfig(
        algo=AlgoConfig(name="ensemble"),
        train=TrainConfig(
            total_timesteps=60_000,
            learning_starts=5_000,
            target_update_interval=5_000,
            buffer_size=100_000,
            exploration_initial_eps=0.0,
            exploration_final_eps=0.0,
        ),
        eval=EvalConfig(freq=20_000, n_episodes=1000, save_replay_buffer=False),
        seed=0,
    )
    train_run(cfg, tmp_path)
    rows = pd.read_csv(tmp_path / "evaluations.csv")
    assert list(rows["timesteps"]) == [20_000, 40_000, 60_000]
    first, last = rows.iloc[0], rows.iloc[-1]
    assert last["collision_free"] >= first["collision_free"] + LEARN_MARGIN_CF
    assert last["performance_index"] >= first["performance_index"] + LEARN_MARGIN_PI


def test_an_ensemble_run_resumes_with_its_members_masks_and_priors(tmp_path):
    from truck_lanes.agents.config import EvalConfig
    from truck_lanes.agents.training import train_run

    def cfg(total: int, resume: bool) -> RunConfig:
        return RunConfig(
            algo=AlgoConfig(name="ensemble", n_members=3, prior_scale=5.0),
            net=NetConfig(name="cnn"),
            train=TrainConfig(
                total_timesteps=total,
                learning_starts=200,
                buffer_size=2000,
                compile_update=False,
                exploration_initial_eps=0.0,
                exploration_final_eps=0.0,
            ),
            eval=EvalConfig(freq=300, n_episodes=5),
            resume=resume,
        )

    train_run(cfg(300, False), tmp_path)
    first = EnsembleDQN.load(tmp_path / "model_300.zip")
    first.load_replay_buffer(tmp_path / "replay_buffer.pkl")
    masks = first.replay_buffer.masks.copy()
    train_run(cfg(600, True), tmp_path)
    final = EnsembleDQN.load(tmp_path / "final_model.zip")
    assert final.num_timesteps == 600 and final.n_members == 3
    for a, b in zip(first.policy.prior.parameters(), final.policy.prior.parameters(), strict=True):
        assert th.equal(a, b)
    final.load_replay_buffer(tmp_path / "replay_buffer.pkl")
    n = first.replay_buffer.size()
    np.testing.assert_array_equal(final.replay_buffer.masks[:n], masks[:n])
    assert pd.read_csv(tmp_path / "evaluations.csv")["timesteps"].tolist() == [300, 600]
