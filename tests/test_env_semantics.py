"""Episode semantics: terminal rewards, the d_max truncation, the observation by hand."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import truck_lanes  # noqa: F401
from truck_lanes.envs import TruckEnv
from truck_lanes.sim import SimParams
from truck_lanes.sim.layout import E_LANE, V_LANE, V_V, V_X
from truck_lanes.sim.scenario import unavoidable

from .scenes import scene


def env_with(cars: list[tuple[float, int, float]], agent: str = "agent2", **kw: object) -> TruckEnv:
    env = gym.make("TruckHighway-v0", agent=agent).unwrapped
    env.reset(seed=0)
    env.sim.load(0, scene(cars, **kw))  # type: ignore[arg-type]
    return env


def test_off_road_lane_change_terminates_with_minus_10() -> None:
    env = env_with([(150.0, 0, 25.0)], agent="agent1")
    _, _, term, trunc, _ = env.step(1)  # left: lane 1 -> 2
    assert not term and not trunc
    _, r, term, trunc, info = env.step(1)  # left again: lane 3 does not exist
    assert term and not trunc
    assert info["off_road"] and not info["collision"]
    assert info["rewards"]["off_road"] == -10.0
    assert info["rewards"]["lane_change"] == -1.0
    assert r == pytest.approx(-11.0)


def test_collision_terminates_with_minus_10() -> None:
    # A stopped car 5 m ahead of the truck's front bumper; keep speed.
    front = SimParams().truck.length / 2
    env = env_with([(front + 5.0 + 2.4, 1, 0.0)], agent="agent2")
    _, r, term, trunc, info = env.step(0)
    assert term and not trunc
    assert info["collision"] and not info["off_road"]
    assert info["rewards"]["collision"] == -10.0
    assert r == pytest.approx(
        -10.0 + info["rewards"]["progress"] + info["rewards"]["near_collision"]
    )
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


def test_near_collision_costs_10_without_terminating() -> None:
    # A car cruising at the ego's speed 3 m ahead: too close, but no crash.
    front = SimParams().truck.length / 2
    env = env_with([(front + 3.0 + 2.4, 1, 25.0)], agent="agent2")
    _, _, term, trunc, info = env.step(0)
    assert not term and not trunc
    assert info["near_collision"]
    assert info["rewards"]["near_collision"] == -10.0


@pytest.mark.parametrize(
    ("env_id", "d_max"), [("TruckHighway-v0", 800.0), ("TruckOvertake-v0", 1200.0)]
)
def test_end_at_d_max_is_truncated_never_terminated(env_id: str, d_max: float) -> None:
    env = gym.make(env_id, agent="agent1")
    for seed in range(5):
        env.reset(seed=seed)
        progress = 0.0
        while True:
            _, _, term, trunc, info = env.step(0)  # stay: IDM never crashes
            progress += info["rewards"]["progress"]
            assert not term
            if trunc:
                break
        assert info["distance"] >= d_max
        # Progress is clipped at d_max: the episode's total is exactly d_max / 25 m.
        assert progress == pytest.approx(d_max / 25.0)


def test_time_limit_truncates_a_stopped_truck() -> None:
    env = gym.make("TruckHighway-v0", agent="agent2", sim={"scenario": {"max_duration": 20.0}})
    env.reset(seed=0)
    steps = 0
    while True:
        _, _, term, trunc, info = env.step(2)  # full brake, forever
        steps += 1
        if term or trunc:
            break
    assert trunc and not term and steps == 20
    assert info["speed"] == 0.0


def test_observation_of_a_hand_built_scene() -> None:
    # Ego in lane 1 at 20 m/s. Cars: (centre x, lane, speed).
    cars = [(-60.0, 0, 30.0), (40.0, 1, 18.0), (10.0, 2, 22.0), (250.0, 2, 20.0)]
    env = env_with(cars, ego_speed=20.0)
    obs = env.sim.observe(np.zeros(1, dtype=np.int64))[0]
    expected = [20 / 25, 1.0, 1.0]
    # Sorted by |Δs|: 10, 40, -60, 250 (clipped to 1).
    expected += [10 / 200, (22 - 20) / 33.3, 0.5]
    expected += [40 / 200, (18 - 20) / 33.3, 0.0]
    expected += [-60 / 200, (30 - 20) / 33.3, -0.5]
    expected += [1.0, (20 - 20) / 33.3, 0.5]
    expected += [-1.0, 0.0, 0.0] * 4  # absent slots
    assert obs.dtype == np.float32
    assert obs == pytest.approx(np.array(expected, dtype=np.float32), abs=1e-6)


def test_overtaking_observation_counts_the_oncoming_lane_and_signs_speeds() -> None:
    env = gym.make("TruckOvertake-v0", agent="agent2").unwrapped
    env.reset(seed=0)
    sc = scene(
        [(60.0, 0, 20.0), (400.0, 1, 20.0), (500.0, 1, 18.0)],
        ego_lane=0,
        ego_speed=25.0,
        directions=[1.0, -1.0, -1.0],
    )
    env.sim.load(0, sc)
    obs = env.sim.observe(np.zeros(1, dtype=np.int64))[0]
    assert obs[1] == 1.0 and obs[2] == 0.0  # the oncoming lane counts as a lane to the left
    # Δs_max is 1,000 m when overtaking (envs 0.2): both oncoming cars are in sight.
    assert obs[3:6] == pytest.approx([60 / 1000, (20 - 25) / 33.3, 0.0], abs=1e-6)
    assert obs[6:9] == pytest.approx([400 / 1000, (-20 - 25) / 33.3, 0.5], abs=1e-6)
    assert obs[9:12] == pytest.approx([500 / 1000, (-18 - 25) / 33.3, 0.5], abs=1e-6)
    assert obs[12:] == pytest.approx([-1.0, 0.0, 0.0] * 5)


def test_info_carries_reward_terms_distance_speed_and_flags() -> None:
    env = gym.make("TruckHighway-v0", agent="agent1")
    env.reset(seed=2)
    _, r, _, _, info = env.step(0)
    assert set(info["rewards"]) == {
        "progress",
        "collision",
        "off_road",
        "near_collision",
        "lane_change",
    }
    assert r == pytest.approx(sum(info["rewards"].values()))
    assert info["distance"] == pytest.approx(25.0 * info["rewards"]["progress"])
    for key in ("mean_speed", "speed", "collision", "off_road", "near_collision"):
        assert key in info


@pytest.mark.parametrize(
    ("sim", "reward", "scale"),
    [
        ({"decision_interval": 2.0}, {}, 2.0 * 25.0),  # Δt·v_max follows Δt
        ({"scenario": {"ego_max_speed": 30.0}}, {}, 30.0),  # and v_max
        ({"decision_interval": 2.0}, {"progress_scale": 10.0}, 10.0),  # unless given
    ],
)
def test_progress_is_distance_over_dt_times_v_max(sim, reward, scale) -> None:
    env = gym.make("TruckHighway-v0", agent="agent1", sim=sim, reward=reward)
    env.reset(seed=2)
    _, _, _, _, info = env.step(0)
    assert info["distance"] > 0
    assert info["rewards"]["progress"] == pytest.approx(info["distance"] / scale)


def test_rejection_rule_fires_on_an_unavoidable_start() -> None:
    params = SimParams()
    fast_behind = scene([(-15.0, 1, 33.0)], ego_speed=16.0)  # 3.4 m gap, 17 m/s faster
    assert unavoidable(fast_behind, params)
    assert not unavoidable(scene([(-80.0, 1, 33.0)], ego_speed=16.0), params)
    # Other lanes and slower followers never count.
    assert not unavoidable(scene([(-15.0, 0, 33.0)], ego_speed=16.0), params)
    assert not unavoidable(scene([(-15.0, 1, 10.0)], ego_speed=16.0), params)


def test_highway_start_state_follows_the_paper() -> None:
    env = gym.make("TruckHighway-v0").unwrapped
    for seed in range(50):
        env.reset(seed=seed)
        veh = env.sim.veh[0]
        assert veh[0, V_V] == 25.0 and env.sim.ego[0, E_LANE] == 1  # 25 m/s, middle lane
        x, lane, v = veh[1:, V_X], veh[1:, V_LANE], veh[1:, V_V]
        assert np.all(np.abs(x) <= 100.0)
        assert np.all((v[x > 0] >= 16.7) & (v[x > 0] <= 23.6))
        assert np.all((v[x < 0] >= 26.4) & (v[x < 0] <= 33.3))
        for ln in range(3):
            xs = np.sort(x[lane == ln])
            assert np.all(np.diff(xs) - 4.8 >= 25.0 - 1e-9)


def test_episode_end_per_row_of_a_batch() -> None:
    from truck_lanes.sim import BatchedSim
    from truck_lanes.sim.layout import E_COLL, E_DIST, E_OFF, E_TIME

    params = SimParams()
    sim = BatchedSim(params, batch_size=6)
    rng = np.random.default_rng(0)
    for row in range(6):
        sim.reset(row, rng)
    d_max, limit = params.scenario.d_max, params.scenario.max_duration
    sim.ego[:, E_DIST], sim.ego[:, E_TIME] = d_max - 1.0, 10.0
    sim.ego[0, [E_COLL, E_DIST]] = 1.0, d_max  # a crash on the last metre still terminates
    sim.ego[1, E_OFF] = 1.0
    sim.ego[2, E_DIST] = d_max  # reaching d_max exactly truncates
    sim.ego[3, E_TIME] = limit  # so does the time limit
    sim.ego[4, E_DIST] = np.nextafter(d_max, 0.0)
    # Rows in any order and subset: the flags follow the rows asked for.
    rows = np.array([5, 4, 3, 2, 1, 0])
    terminated, truncated = sim.episode_end(rows)
    assert terminated.tolist() == [False, False, False, False, True, True]
    assert truncated.tolist() == [False, False, True, True, False, False]
    terminated, truncated = sim.episode_end(np.array([2]))
    assert terminated.dtype == truncated.dtype == np.bool_
    assert (terminated.tolist(), truncated.tolist()) == ([False], [True])
