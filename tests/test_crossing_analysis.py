"""The crossing's analyses: discounted returns, failure kinds, and the oracle planner."""

from __future__ import annotations

import numpy as np
import pytest

from experiments import collision_analysis
from experiments.crossing_returns import GAMMA, discounted_returns
from tests.test_crossing import CAR, PARAMS, ROWS, STOP, TRUCK, crossing, step
from truck_lanes.envs import (
    EVAL_SEED_BASE,
    CrossingPlanner,
    TruckCrossingEnv,
    make_policy,
    make_sim_params,
    run_episodes,
)
from truck_lanes.sim import BatchedSim

ACCEL2 = 3


class FullThrottle:
    """+2 m/s² at every decision: a truck that never yields."""

    name = "full-throttle"
    agent = "agent2"

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        return np.full(len(rows), ACCEL2, dtype=np.int64)


def test_discounted_returns_are_the_envs_rewards_discounted() -> None:
    seeds = EVAL_SEED_BASE + np.arange(3)
    ours = discounted_returns(make_policy("scripted", "crossing"), "crossing", seeds)
    env = TruckCrossingEnv()
    for i, seed in enumerate(seeds):
        driver = make_policy("scripted", "crossing")  # it remembers its decision per batch
        obs, _ = env.reset(seed=int(seed))
        g, k, done = 0.0, 0, False
        terms = dict.fromkeys(ours.terms, 0.0)
        while not done:
            a = int(driver.act(obs[None], env.crossing_sim, np.zeros(1, dtype=np.int64))[0])
            obs, reward, term, trunc, info = env.step(a)
            g += GAMMA**k * reward
            for name, value in info["rewards"].items():
                terms[name] += GAMMA**k * value
            k, done = k + 1, term or trunc
        assert ours.total[i] == pytest.approx(g, abs=1e-9)
        assert ours.steps[i] == k
        for name, value in terms.items():
            assert ours.terms[name][i] == pytest.approx(value, abs=1e-9), name
    # A collision-free episode's as-trained return swaps its last reward for a longer road.
    assert not ours.collided.any()
    assert np.all(ours.as_trained > ours.total)


def test_the_watch_reads_each_lanes_lag_from_the_observation() -> None:
    v, reach = 10.0, 0.5 * CAR.length + 0.5 * TRUCK.width
    sim = crossing([(0, 30.0 + reach, v), (1, -50.0, v)], front=STOP, speed=0.0)
    watch = collision_analysis.CrossingWatch(1, PARAMS)
    lags = watch.lags(sim.observe(ROWS))
    # The near lane's car arrives in 3 s; the far lane's has passed.
    assert lags[0, 0] == pytest.approx(30.0 / v, rel=1e-5)
    assert lags[0, 1] == np.inf
    # A car in the truck's path leaves no gap.
    sim = crossing([(1, 0.0, v)], front=STOP, speed=0.0)
    assert watch.lags(sim.observe(ROWS))[0, 1] == 0.0


def test_every_failure_of_a_truck_that_never_yields_gets_a_consistent_kind() -> None:
    n = 40
    rows = collision_analysis._crossing_rows(FullThrottle(), n, None)
    kinds = [r["kind"] for r in rows]
    assert set(kinds) <= set(collision_analysis.CROSSING_KINDS)
    crashes = [r for r in rows if r["collided"]]
    assert crashes, "a truck that never yields collides in 40 episodes"
    for r in crashes:
        assert r["entered"] and r["entry_speed"] > 0.0
        assert r["kind"] != "stopped in the conflict zone", "it never stands"
        if r["kind"] == "car into the trailer":
            assert r["hit_body"] == "trailer"
        else:
            assert r["hit_body"] == "tractor"
            passing = r["kind"] == "into a passing car"
            assert bool(r["other_gap_at_entry_s"] == 0.0) == passing
    for r in rows:
        if not r["collided"]:
            assert r["forced_braking"] > 0 or r["near_collisions"] > 0
    # Every failure is found: the harness counts as many with a collision.
    ep = run_episodes(FullThrottle(), make_sim_params("crossing"), EVAL_SEED_BASE + np.arange(n))
    assert len(crashes) == int(ep.collided.sum())
    assert ep.forced_braking is not None
    failed = ep.collided | (ep.forced_braking > 0) | (ep.near_collisions > 0)
    assert len(rows) == int(failed.sum())


def test_the_planner_lets_a_close_car_pass_and_then_crosses_cleanly() -> None:
    car = (0, 30.0, 14.0)  # a near-lane car 2 s from the truck's path
    # Full throttle from the line collides with it.
    sim = crossing([car], front=STOP, speed=0.0)
    for _ in range(10):
        if any(step(sim, 2.0)):
            break
    assert sim.status(0).collided
    planner = CrossingPlanner()
    sim = crossing([car], front=STOP, speed=0.0)
    for _ in range(60):
        a = int(planner.act(sim.observe(ROWS), sim, ROWS)[0])
        term, trunc = step(sim, (0.0, -2.0, -9.0, 2.0)[a])
        if term or trunc:
            break
    assert trunc and not term
    assert sim.outcomes()["forced_braking"][0] == 0
    assert sim.status(0).near_collisions == 0


def test_the_planner_goes_at_once_on_an_empty_road() -> None:
    sim = crossing([(1, 5000.0, 14.0)], front=STOP - 30.0, speed=10.0)
    assert CrossingPlanner().act(sim.observe(ROWS), sim, ROWS)[0] == ACCEL2
