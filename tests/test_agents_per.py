"""Prioritized experience replay: the trees, sampling, weights, β and the DQN seam."""

import pickle

import numpy as np
import pytest
import torch as th
from stable_baselines3 import DQN

from truck_lanes.agents.per import (
    NEEDS_DOUBLE_DQN,
    PER_ALPHA,
    PER_BETA0,
    PER_EPS,
    PrioritizedReplayBuffer,
    SumMinTree,
)

from .fixtures import ACT, OBS, add
from .stub_env import StubTruckEnv

CHI2_DF7_P001 = 24.322
"""The 99.9 % quantile of χ² with 7 degrees of freedom (8 cells)."""


def per_buffer(size=100, **kw):
    kw.setdefault("reports_td_errors", True)
    return PrioritizedReplayBuffer(size, OBS, ACT, device="cpu", **kw)


def chi2(counts, probs):
    expected = probs * counts.sum()
    return float(((counts - expected) ** 2 / expected).sum())


# ----------------------------------------------------------------- the tree


@pytest.mark.parametrize("capacity", [1, 7, 8, 1000])
def test_sum_tree_total_equals_leaves_after_random_updates(capacity):
    rng = np.random.default_rng(0)
    tree = SumMinTree(capacity)
    for _ in range(300):
        idx = rng.integers(0, capacity, size=rng.integers(1, 40))
        tree.set(idx, rng.exponential(size=idx.size) ** 0.6)
        leaves = tree.leaves()
        assert tree.total == pytest.approx(leaves.sum(), rel=1e-12)
        set_leaves = leaves[np.isin(np.arange(capacity), np.flatnonzero(leaves))]
        assert tree.min_value == set_leaves.min()
    # Every inner node is the sum (min) of its children: no drift anywhere in the tree.
    inner = np.arange(1, tree.leaf0)
    np.testing.assert_array_equal(tree.sum[inner], tree.sum[2 * inner] + tree.sum[2 * inner + 1])
    np.testing.assert_array_equal(
        tree.min[inner], np.minimum(tree.min[2 * inner], tree.min[2 * inner + 1])
    )


def test_tree_find_walks_prefix_sums_and_skips_empty_leaves():
    tree = SumMinTree(5)
    tree.set(np.array([0, 1, 3]), np.array([1.0, 2.0, 3.0]))  # leaf 2 and 4 empty
    found = tree.find(np.array([0.0, 0.999, 1.0, 2.999, 3.0, 5.999, 6.0, 1e9]))
    assert found.tolist() == [0, 0, 1, 1, 3, 3, 3, 3]  # past the end: the last non-empty leaf


def test_tree_rejects_bad_indices():
    tree = SumMinTree(4)
    with pytest.raises(IndexError, match="out of range"):
        tree.set(np.array([4]), np.array([1.0]))
    with pytest.raises(ValueError, match="shapes"):
        tree.set(np.array([0, 1]), np.array([1.0]))


# ----------------------------------------------------------------- sampling and weights


def filled(priorities, **kw):
    buf = per_buffer(len(priorities), **kw)
    for k in range(len(priorities)):
        add(buf, k)
    buf.update_priorities(np.arange(len(priorities)), np.asarray(priorities) - buf.eps)
    return buf


def test_sampling_frequencies_match_priorities_chi2():
    p = np.array([0.1, 0.5, 1.0, 2.0, 0.05, 3.0, 0.7, 1.5])
    buf = filled(p)
    th.manual_seed(0)
    counts = np.zeros(p.size)
    for _ in range(3000):  # 96,000 draws in the training batch size
        idx, _ = buf.sample_prioritized(32)
        counts += np.bincount(idx.numpy(), minlength=p.size)
    target = p**PER_ALPHA / (p**PER_ALPHA).sum()
    # Stratified sampling (one draw per segment) has less variance than multinomial
    # draws, so the multinomial χ² quantile is a conservative bound for the right P.
    assert chi2(counts, target) < CHI2_DF7_P001
    # The same counts reject the distributions a plausible bug would give: a slightly wrong
    # α (0.5), α ignored (P ∝ p), and uniform sampling, each far over the threshold.
    assert chi2(counts, p**0.5 / (p**0.5).sum()) > 10 * CHI2_DF7_P001
    assert chi2(counts, p / p.sum()) > 100 * CHI2_DF7_P001
    assert chi2(counts, np.full(p.size, 1 / p.size)) > 100 * CHI2_DF7_P001


def test_is_weights_equal_the_formula_on_a_hand_computed_case():
    # α = 0.5, priorities 1, 4, 9, 16: p^α = 1, 2, 3, 4, Σ = 10, P = 0.1 .. 0.4, N = 4.
    buf = filled([1.0, 4.0, 9.0, 16.0], alpha=0.5, beta0=0.5, beta_steps=100)
    buf.set_timesteps(0)  # β = 0.5
    th.manual_seed(0)
    idx, w = buf.sample_prioritized(4000)
    # w_i = (N·P(i))^(−β) / max_j w_j, max_j at P = 0.1: (0.4)^-0.5 = 1.5811.
    hand = {0: 1.0, 1: (0.8**-0.5) / (0.4**-0.5), 2: (1.2**-0.5) / (0.4**-0.5), 3: 0.5}
    assert hand[1] == pytest.approx(0.70710678) and hand[2] == pytest.approx(0.57735027)
    for i, wi in zip(idx.tolist(), w.tolist(), strict=True):
        assert wi == pytest.approx(hand[i], rel=1e-6)
    assert w.dtype == th.float32 and set(idx.tolist()) == {0, 1, 2, 3}
    buf.set_timesteps(100)  # β = 1: w_i = P_min / P(i)
    idx, w = buf.sample_prioritized(400)
    np.testing.assert_allclose(w.numpy(), 1.0 / (idx.numpy() + 1.0), rtol=1e-6)


def test_new_transitions_get_the_max_priority():
    buf = per_buffer(10)
    for k in range(4):
        add(buf, k)
    np.testing.assert_allclose(buf.priorities(), 1.0)  # nothing seen yet: 1
    buf.update_priorities(np.array([0, 1, 2]), np.array([0.2, 5.0, 0.1]))
    assert buf.max_priority == pytest.approx(5.0 + PER_EPS)
    buf.update_priorities(np.array([1]), th.tensor([0.3]))  # the max is the largest ever seen
    add(buf, 4)
    np.testing.assert_allclose(
        buf.priorities(), [0.2 + PER_EPS, 0.3 + PER_EPS, 0.1 + PER_EPS, 1.0, 5.0 + PER_EPS]
    )
    for k in range(5, 13):  # wrap around: an overwritten slot gets the max priority too
        add(buf, k)
    assert buf.priorities()[0] == pytest.approx(5.0 + PER_EPS)


def test_replay_rule_still_drops_successful_ends():
    buf = per_buffer(10)
    add(buf, 0)
    add(buf, 1, done=True, truncated=True)
    add(buf, 2, done=True)
    assert buf.size() == 2 and buf.n_dropped == 1
    assert buf.tree.leaves()[2:].sum() == 0.0  # no priority for a slot never written
    b = buf.sample(64)
    assert set(b.observations[:, 0].tolist()) <= {0.0, 2.0}
    assert ((b.observations[:, 0] == 2.0) == (b.dones[:, 0] == 1.0)).all()


def test_sample_returns_stored_fields_weights_and_indices():
    buf = per_buffer(20)
    for k in range(20):
        add(buf, k)
    b = buf.sample(32)
    assert b.weights.shape == (32,) and b.indices.shape == (32,)
    assert b.indices.dtype == np.int64
    np.testing.assert_array_equal(b.observations[:, 0].numpy(), b.indices.astype(np.float32))
    th.testing.assert_close(b.next_observations, b.observations + 0.5)
    assert (b.actions[:, 0].numpy() == b.indices % 6).all()
    assert th.allclose(b.weights, th.ones(32))  # all at the max priority


def test_uniform_sample_paths_refuse():
    buf = per_buffer(10)
    add(buf, 0)
    with pytest.raises(NotImplementedError, match="weights"):
        buf.sample_tensors(4)


def test_bad_td_errors_are_rejected():
    buf = filled([1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        buf.update_priorities(np.array([0]), np.array([np.nan]))
    with pytest.raises(ValueError, match="TD errors"):
        buf.update_priorities(np.array([0, 1]), np.array([0.1]))


@pytest.mark.parametrize(
    ("kw", "named"),
    [
        ({"alpha": 0.0}, "alpha"),
        ({"beta0": 1.5}, "beta0"),
        ({"beta_steps": 0}, "beta_steps"),
        ({"eps": 0.0}, "eps"),
    ],
)
def test_bad_parameters_name_the_field(kw, named):
    with pytest.raises(ValueError, match=named):
        per_buffer(10, **kw)


def test_beta_anneals_linearly_over_absolute_steps_and_pickles_with_priorities():
    buf = filled([0.5, 1.0, 2.0], beta_steps=1000)
    assert buf.beta_at(0) == PER_BETA0
    assert buf.beta_at(500) == pytest.approx(0.7)
    assert buf.beta_at(1000) == buf.beta_at(10**9) == 1.0
    buf.set_timesteps(250)
    clone = pickle.loads(pickle.dumps(buf))
    assert clone.beta == pytest.approx(0.55)
    np.testing.assert_array_equal(clone.priorities(), buf.priorities())
    assert clone.max_priority == buf.max_priority
    th.manual_seed(3)
    a = buf.sample(16)
    th.manual_seed(3)
    b = clone.sample(16)
    np.testing.assert_array_equal(a.indices, b.indices)
    th.testing.assert_close(a.weights, b.weights)


# ----------------------------------------------------------------- the seam


def test_stock_sb3_dqn_with_this_buffer_fails_naming_double_dqn():
    env = StubTruckEnv("agent2", episode_steps=15)
    with pytest.raises(ValueError, match="DoubleDQN") as err:
        DQN("MlpPolicy", env, replay_buffer_class=PrioritizedReplayBuffer, buffer_size=100)
    assert str(err.value) == NEEDS_DOUBLE_DQN
    assert "update_priorities" in NEEDS_DOUBLE_DQN
