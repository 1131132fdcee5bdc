"""The evaluation harness: reference against itself, scripted drivers, batch == single env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import truck_lanes  # noqa: F401
from truck_lanes.envs.evaluation import EVAL_SEED_BASE, PI_HIST_EDGES, evaluate
from truck_lanes.envs.policies import make_policy


@pytest.mark.parametrize("scenario", ["highway", "overtake"])
def test_reference_against_itself_is_exactly_one(scenario: str) -> None:
    r = evaluate(make_policy("reference", scenario), scenario, 200)
    assert r.collision_free == 1.0
    assert np.all(r.pi == 1.0)
    assert r.reference_collision_free == 1.0


def test_stay_is_safe_but_slower_and_random_collides() -> None:
    stay = evaluate(make_policy("stay"), "highway", 200)
    assert stay.collision_free == 1.0
    assert stay.performance_index < 1.0
    # Where the ego's lane is free the whole way, every policy matches the reference.
    assert 0.2 < np.mean(stay.pi == 1.0) < 0.8
    rnd = evaluate(make_policy("random", agent="agent2"), "highway", 200)
    assert rnd.collision_free < 0.2
    assert set(rnd.action_shares) == {"keep", "brake2", "brake9", "accel2", "left", "right"}
    assert sum(rnd.action_shares.values()) == pytest.approx(1.0)


def test_batched_evaluation_equals_single_env_episodes() -> None:
    # The harness must reproduce exactly what the gymnasium env does for the same seed.
    n = 8
    r = evaluate(make_policy("reference"), "highway", n)
    env = gym.make("TruckHighway-v0", agent="agent1").unwrapped
    policy = make_policy("reference")
    rows = np.zeros(1, dtype=np.int64)
    for i in range(n):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + i)
        while True:
            a = int(policy.act(obs[None], env.sim, rows)[0])
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        assert info["distance"] == r.episodes.distance[i]
        assert info["mean_speed"] == pytest.approx(r.episodes.mean_speed[i], rel=1e-12)


def test_row_has_the_evaluations_csv_columns() -> None:
    r = evaluate(make_policy("stay"), "highway", 50)
    row = r.as_row()
    assert row["collision_free"] == r.collision_free
    assert sum(row[f"pi_hist/{i}"] for i in range(len(PI_HIST_EDGES) - 1)) == 50
    assert {"action_share/stay", "action_share/left", "action_share/right"} <= set(row)


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="n_episodes=0 is out of range"):
        evaluate(make_policy("stay"), "highway", 0)
    with pytest.raises(ValueError, match="scenario='city' is not allowed"):
        evaluate(make_policy("stay"), "city", 10)
    with pytest.raises(ValueError, match="policy='mobil' is not allowed"):
        make_policy("mobil")
