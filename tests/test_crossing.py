"""The unsignalled crossing (TruckCrossing-v0): physics on hand-built scenes, the drivers,
the env's semantics and its error paths."""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import pytest

import truck_lanes  # noqa: F401  (registers the envs)
from truck_lanes.envs import evaluate, make_policy, make_sim_params
from truck_lanes.envs.crossing_policies import (
    CrossingScriptedDriver,
    EmptyRoadDriver,
    GapAcceptanceDriver,
    lags,
)
from truck_lanes.sim import BatchedSim, Scenario, SimParams
from truck_lanes.sim.crossing import (
    C_EDGE,
    C_STOP,
    X_HOLD,
    CrossingSim,
    stop_line,
)
from truck_lanes.sim.geometry import boxes_overlap
from truck_lanes.sim.layout import V_ACC, V_PSI, V_V, V_X, V_Y, tractor_box, trailer_box

PARAMS = make_sim_params("crossing")
TRUCK = PARAMS.truck
CAR = PARAMS.car
STOP = stop_line(PARAMS)
W = PARAMS.scenario.lane_width
ROWS = np.zeros(1, dtype=np.int64)


def crossing(
    cars: Sequence[tuple[int, float, float]] = (),
    *,
    front: float = STOP,
    speed: float = 0.0,
    params: SimParams = PARAMS,
) -> CrossingSim:
    """A batch-of-one crossing with the truck's front at ``front`` and cars
    ``(lane, distance of the centre to the conflict point, speed)``; lane 0 drives towards
    -y (the near lane), lane 1 towards +y. Each car's desired speed is its initial speed."""
    n = len(cars)
    dirs = np.array([1.0 if lane == 1 else -1.0 for lane, _, _ in cars])
    dist = np.array([d for _, d, _ in cars], dtype=float)
    v = np.array([c[2] for c in cars], dtype=float)
    sc = Scenario(
        ego_x=front - 0.5 * TRUCK.length,
        ego_lane=0,
        ego_speed=speed,
        car_x=-dirs * dist,
        car_lane=np.array([lane for lane, _, _ in cars], dtype=np.int64),
        car_dir=dirs,
        car_speed=v,
        traj_starts=np.full((n, 1), -1e9),
        traj_speeds=v[:, None],
    )
    sim = BatchedSim(params.replace(scenario={"n_cars": max(n, 1)}), 1)
    assert isinstance(sim, CrossingSim)
    sim.load(0, sc)
    return sim


def step(sim: CrossingSim, accel: float | None = None) -> tuple[bool, bool]:
    """One decision: IDM (``accel=None``, towards the stop line while held) or a held
    acceleration; returns ``(terminated, truncated)``."""
    sim.command(
        ROWS, np.zeros(1, dtype=np.int64), np.array([accel or 0.0]), np.array([accel is None])
    )
    sim.advance(ROWS)
    term, trunc = sim.episode_end(ROWS)
    return bool(term[0]), bool(trunc[0])


def run(sim: CrossingSim, seconds: int, accel: float | None = None) -> list[np.ndarray]:
    """Decisions until the episode ends or ``seconds`` pass; the vehicle states after each."""
    out = []
    for _ in range(seconds):
        term, trunc = step(sim, accel)
        out.append(sim.veh[0].copy())
        if term or trunc:
            break
    return out


def test_the_batched_sim_builds_the_crossing_and_the_truck_starts_where_drawn() -> None:
    sim = BatchedSim(PARAMS, 16)
    assert isinstance(sim, CrossingSim)
    for i in range(16):
        sc = sim.reset(i, np.random.default_rng(i))
        front = sc.ego_x + 0.5 * TRUCK.length
        assert 100.0 <= STOP - front <= 200.0
        assert 5.0 <= sc.ego_speed <= 15.0
        # Every car starts upstream of the conflict point, in the lane of its direction.
        assert np.all(-sc.car_dir * sc.car_x > 0.0)
        assert np.array_equal(sc.car_lane, (sc.car_dir > 0).astype(int))
    assert np.all(sim.veh[:, 1:, V_X] ** 2 == pytest.approx((0.5 * W) ** 2))
    assert np.all(np.abs(sim.veh[:, 1:, V_PSI]) == pytest.approx(0.5 * np.pi))


def test_a_priority_car_passes_through_the_crossing_while_the_truck_waits() -> None:
    sim = crossing([(0, 60.0, 14.0)], front=STOP - 30.0, speed=10.0)
    rec = run(sim, 15)
    assert len(rec) == 15, "the episode ended"
    # The truck stopped at the stop line and never reached the priority road.
    front = sim.veh[0, 0, V_X] + TRUCK.front_from_rear_axle
    assert front == pytest.approx(STOP, abs=0.2)
    assert front < -sim.q[C_EDGE]
    # The car kept its speed and is far past the conflict point.
    assert sim.veh[0, 1, V_V] == pytest.approx(14.0, abs=1e-6)
    assert sim.veh[0, 1, V_Y] < -100.0
    assert not sim.status(0).collided
    assert sim.outcomes()["forced_braking"][0] == 0


def test_the_truck_that_enters_in_front_of_a_close_car_collides() -> None:
    # The near lane's car is 15 m from the conflict point: it cannot stop for the truck.
    sim = crossing([(0, 15.0, 14.0)], front=STOP, speed=8.0)
    run(sim, 5, accel=2.0)
    st = sim.status(0)
    assert st.collided and st.collided_with == 1


def test_the_truck_that_enters_a_large_gap_clears_it() -> None:
    sim = crossing([(0, 250.0, 14.0), (1, 260.0, 14.0)], front=STOP, speed=0.0)
    rec = run(sim, 60, accel=2.0)
    term, trunc = sim.episode_end(ROWS)
    assert trunc[0] and not term[0]
    rear = sim.veh[0, 0, V_X] - TRUCK.trailer_rear
    assert rear >= sim.params.scenario.lane_width + sim.params.crossing.clear_distance
    assert len(rec) < 60
    assert sim.outcomes()["forced_braking"][0] == 0 and sim.status(0).near_collisions == 0


def test_a_priority_car_brakes_for_the_truck_in_its_lane() -> None:
    # The truck stands across the near lane; the car stops before its body.
    sim = crossing([(0, 120.0, 14.0)], front=0.5 * W + 2.0, speed=0.0)
    rec = run(sim, 40, accel=0.0)
    assert len(rec) == 40 and not sim.status(0).collided
    assert min(v[1, V_ACC] for v in rec) < -0.5
    assert sim.veh[0, 1, V_V] < 0.05
    gap = sim.veh[0, 1, V_Y] - 0.5 * CAR.length - 0.5 * TRUCK.width
    assert 0.0 < gap == pytest.approx(PARAMS.idm.d0, abs=1.0)


def test_a_car_that_must_brake_hard_for_the_truck_counts_as_forced_braking() -> None:
    # 40 m at 14 m/s: more than b_safe = 4 m/s² of braking, but no collision.
    sim = crossing([(0, 40.0, 14.0)], front=0.5 * W + 2.0, speed=0.0)
    run(sim, 10, accel=0.0)
    assert not sim.status(0).collided
    assert sim.outcomes()["forced_braking"][0] >= 1
    # The far lane's car does not see a truck that is not in its lane.
    sim = crossing([(1, 40.0, 14.0)], front=-0.5, speed=0.0)
    run(sim, 2, accel=0.0)
    assert sim.outcomes()["forced_braking"][0] == 0
    assert sim.veh[0, 1, V_V] == pytest.approx(14.0)


@pytest.mark.parametrize("body", ["tractor", "trailer"])
def test_both_bodies_of_the_truck_count_for_collisions(body: str) -> None:
    # Standing so that only one body reaches into the near lane (car body x in ±0.9 m
    # about -w/2): the tractor's front just in, or the tractor gone and the trailer across.
    front = -0.5 * W + 0.5 if body == "tractor" else 0.5 * W + 4.0
    sim = crossing([(0, 8.0, 12.0)], front=front, speed=0.0)
    tx, ty, tp, thl, thw = tractor_box(sim.veh, 0, sim.p)
    lx, ly, lp, lhl, lhw = trailer_box(sim.veh, sim.ego, 0, sim.p)
    lane_x = -0.5 * W
    in_lane = {
        "tractor": tx + thl > lane_x - 0.5 * CAR.width and tx - thl < lane_x + 0.5 * CAR.width,
        "trailer": lx + lhl > lane_x - 0.5 * CAR.width and lx - lhl < lane_x + 0.5 * CAR.width,
    }
    assert in_lane[body] and not in_lane["trailer" if body == "tractor" else "tractor"]
    run(sim, 3, accel=0.0)
    st = sim.status(0)
    assert st.collided and st.collided_with == 1
    car = sim.veh[0, 1]
    hit = {
        "tractor": boxes_overlap(tx, ty, tp, thl, thw, car[V_X], car[V_Y], car[V_PSI], 2.4, 0.9),
        "trailer": boxes_overlap(lx, ly, lp, lhl, lhw, car[V_X], car[V_Y], car[V_PSI], 2.4, 0.9),
    }
    assert hit[body]


def test_a_near_collision_needs_a_car_close_to_the_truck_in_the_crossing() -> None:
    # A car passes the truck that stands at the stop line: no overlap in x, no flag.
    sim = crossing([(0, 40.0, 14.0)], front=STOP, speed=0.0)
    run(sim, 6)
    assert sim.status(0).near_collisions == 0
    # The truck stands in the near lane 0.3 m from a slow car that has just passed it.
    sim = crossing([(0, -4.0, 1.0)], front=-0.5, speed=0.0)
    run(sim, 1, accel=0.0)
    st = sim.status(0)
    assert st.near_collision and not st.collided


def test_the_observation_reports_distances_to_the_conflict_zone_and_point() -> None:
    sim = crossing([(0, 30.0, 14.0), (1, -20.0, 10.0), (1, 100.0, 12.0)], front=STOP - 40.0)
    obs = sim.observe(ROWS)[0]
    r = sim.params.obs_range
    assert obs[0] == 0.0
    assert obs[1] * r == pytest.approx(-sim.q[C_EDGE] - (STOP - 40.0), abs=1e-4)
    rear = STOP - 40.0 - TRUCK.length
    assert obs[2] * r == pytest.approx(sim.q[C_EDGE] - rear, abs=1e-4)
    cars = obs[3:].reshape(8, 3)
    # Nearest first by |distance|: the passed far-lane car (-20 m), then 30 m, then 100 m.
    assert cars[0] * np.array([r, sim.params.obs_speed, 1.0]) == pytest.approx(
        [-20.0, 10.0, 1.0], abs=1e-3
    )
    assert cars[1] * np.array([r, sim.params.obs_speed, 1.0]) == pytest.approx(
        [30.0, 14.0, -1.0], abs=1e-3
    )
    assert cars[2, 0] * r == pytest.approx(100.0, abs=1e-3)
    assert np.array_equal(cars[3:], np.tile([-1.0, 0.0, 0.0], (5, 1)))
    assert sim.q[C_STOP] == STOP


def test_the_reference_rejects_a_gap_below_its_critical_gap_and_takes_a_larger_one() -> None:
    driver = GapAcceptanceDriver()
    t_c = driver.params.critical_gap
    assert t_c == 7.5
    v = 14.0
    edge = 0.5 * CAR.length + 0.5 * TRUCK.width
    for lag, released in ((t_c - 1.0, False), (t_c + 0.5, True)):
        sim = crossing([(1, v * lag + edge, v)], front=STOP, speed=0.0)
        assert lags(sim, ROWS)[0] == pytest.approx(lag)
        driver.act(sim.observe(ROWS), sim, ROWS)
        assert bool(sim.cx[0, X_HOLD] == 0.0) is released
    # Rejected, the truck waits at the line until the car has passed, then crosses.
    sim = crossing([(1, v * (t_c - 1.0) + edge, v)], front=STOP, speed=0.0)
    t_go = None
    for t in range(60):
        driver.act(sim.observe(ROWS), sim, ROWS)
        if sim.cx[0, X_HOLD] == 0.0 and t_go is None:
            t_go = t
            assert sim.veh[0, 1, V_Y] > 0.0, "released before the car passed"
        if any(step(sim)):
            break
    assert t_go is not None and not sim.status(0).collided
    assert sim.episode_end(ROWS)[1][0]


def test_the_reference_stops_at_the_line_before_it_accepts_even_an_empty_road() -> None:
    sim = crossing([(1, 5000.0, 14.0)], front=STOP - 60.0, speed=12.0)
    driver = GapAcceptanceDriver()
    speeds = []
    for _ in range(60):
        driver.act(sim.observe(ROWS), sim, ROWS)
        speeds.append(sim.veh[0, 0, V_V])
        if any(step(sim)):
            break
    assert min(speeds) <= driver.params.stopped_speed
    assert sim.episode_end(ROWS)[1][0]


def test_the_empty_road_driver_waits_until_no_car_is_in_sight() -> None:
    r = PARAMS.obs_range
    sim = crossing([(1, 200.0, 14.0)], front=STOP, speed=0.0)
    EmptyRoadDriver().act(sim.observe(ROWS), sim, ROWS)
    assert sim.cx[0, X_HOLD] == 1.0  # a 14 s lag, far above the critical gap, and yet
    sim = crossing([(1, r + 10.0, 14.0)], front=STOP, speed=0.0)
    EmptyRoadDriver().act(sim.observe(ROWS), sim, ROWS)
    assert sim.cx[0, X_HOLD] == 0.0


def test_drivers_refuse_another_scenario() -> None:
    sim = BatchedSim(make_sim_params("highway"), 1)
    sim.reset(0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="crossing only"):
        GapAcceptanceDriver().act(sim.observe(ROWS), sim, ROWS)


def test_reference_and_baselines_on_evaluation_seeds() -> None:
    n = 100
    ref = evaluate(make_policy("reference", "crossing"), "crossing", n)
    assert ref.collision_free == 1.0 and ref.performance_index == pytest.approx(1.0)
    assert ref.forced_braking is not None
    stay = evaluate(make_policy("stay", "crossing"), "crossing", n)
    assert stay.collision_free == 1.0 and stay.forced_braking == 0.0
    # Waiting for an empty road costs time: never faster than the reference.
    assert np.all(stay.pi <= 1.0 + 1e-9) and stay.performance_index < 1.0
    scripted = evaluate(CrossingScriptedDriver(), "crossing", n)
    assert scripted.collision_free > 0.9
    assert set(scripted.action_shares) >= {"keep", "brake2", "brake9", "accel2"}


@pytest.mark.slow
def test_the_reference_is_collision_free_on_the_1000_evaluation_episodes() -> None:
    ref = evaluate(make_policy("reference", "crossing"), "crossing", 1000)
    assert ref.collision_free == 1.0


def test_env_rewards_add_up_and_a_clean_crossing_pays_the_route() -> None:
    env = gym.make("TruckCrossing-v0").unwrapped
    obs, info = env.reset(seed=3)
    assert env.action_space.n == 4 and obs.shape == (27,)
    assert set(info) >= {"route", "forced_braking", "rewards", "collision"}
    total, progress = 0.0, 0.0
    for _ in range(200):
        # Stand still at first (−9 m/s²), then cross at +2 m/s² into the empty road.
        obs, r, term, trunc, info = env.step(3 if info["time"] > 120 else 2)
        assert r == pytest.approx(sum(info["rewards"].values()))
        assert set(info["rewards"]) == {"progress", "collision", "near_collision", "forced_braking"}
        total += r
        progress += info["rewards"]["progress"]
        if term or trunc:
            break
    assert trunc and not term
    assert progress == pytest.approx(info["route"] / 15.0)


def test_env_is_deterministic_per_seed() -> None:
    def rollout(seed: int) -> list[float]:
        env = gym.make("TruckCrossing-v0")
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        out = list(obs)
        for _ in range(50):
            obs, r, term, trunc, _ = env.step(env.action_space.sample())
            out += [*obs, r]
            if term or trunc:
                obs, _ = env.reset()
        return out

    assert rollout(2) == rollout(2)
    assert rollout(2) != rollout(5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"agent": "agent1"}, r"agent='agent1' is not allowed: choose agent2"),
        ({"reward": {"lane_change": -1}}, r"unknown field reward\.'lane_change'"),
        ({"sim": {"scenario": {"n_lanes": 2}}}, r"scenario\.n_lanes=2 is out of range: allowed 1"),
        (
            {"sim": {"crossing": {"start_speed_range": [5.0, 20.0]}}},
            r"crossing\.start_speed_range=.* is out of range: allowed high <= ",
        ),
        ({"sim": {"crossing": {"flow_range": [0.0, 100.0]}}}, r"crossing\.flow_range"),
    ],
)
def test_bad_crossing_arguments_name_the_field(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make("TruckCrossing-v0", **kwargs)


def test_an_action_outside_the_four_raises() -> None:
    env = gym.make("TruckCrossing-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"Discrete\(4\) of the crossing"):
        env.step(4)


def test_the_crossing_renders_both_roads_and_the_truck() -> None:
    from truck_lanes.envs.crossing_rendering import CROSSING_HEIGHT, CROSSING_WIDTH, ZONE
    from truck_lanes.envs.rendering import BODY_COLORS

    env = gym.make("TruckCrossing-v0", render_mode="rgb_array")
    env.reset(seed=1)
    far = env.render()
    assert far.shape == (CROSSING_HEIGHT, CROSSING_WIDTH, 3) and far.dtype == np.uint8
    # Far from the crossing the camera follows the truck: no conflict zone yet.
    assert not np.any(np.all(far == ZONE, axis=-1))
    for _ in range(8):
        env.step(0)  # keep 14.5 m/s: 116 m on, the front is about 35 m before the line
    near = env.render()
    assert np.any(np.all(near == ZONE, axis=-1))
    for kind in ("tractor", "trailer"):
        assert np.any(np.all(near == BODY_COLORS[kind], axis=-1)), kind
    env.close()


def test_scripted_names_the_crossing_driver_and_safety_is_refused() -> None:
    from truck_lanes.agents.config import EnvConfig, RunConfig
    from truck_lanes.envs.baselines import ScriptedDriver

    assert isinstance(make_policy("scripted", "crossing"), CrossingScriptedDriver)
    assert isinstance(make_policy("scripted", "highway", "agent1"), ScriptedDriver)
    from truck_lanes.agents.config import AgentConfig

    crossing = EnvConfig(name="crossing", id="TruckCrossing-v0")
    with pytest.raises(ValueError, match="safety=on is not available for env=crossing"):
        RunConfig(env=crossing, safety=True)
    with pytest.raises(ValueError, match="agent=agent1 is not allowed with env=crossing"):
        RunConfig(env=crossing, agent=AgentConfig(name="agent1"))


def test_the_crossing_env_pickles_mid_episode() -> None:
    import pickle

    env = gym.make("TruckCrossing-v0").unwrapped
    env.reset(seed=1)
    env.step(0)
    clone = pickle.loads(pickle.dumps(env))
    assert isinstance(clone.sim, CrossingSim)
    assert np.array_equal(env.step(3)[0], clone.step(3)[0])


def test_a_four_action_model_is_an_agent2_policy_on_the_crossing() -> None:
    from stable_baselines3 import DQN

    from truck_lanes.agents.policy import SB3Policy

    env = gym.make("TruckCrossing-v0")
    policy = SB3Policy(DQN("MlpPolicy", env, learning_starts=0, buffer_size=100, seed=0))
    assert policy.agent == "agent2"
    result = evaluate(policy, "crossing", 5)
    assert result.n_episodes == 5
    assert result.action_shares["left"] == result.action_shares["right"] == 0.0


def test_rendering_an_agent1_driver_at_the_crossing_names_the_way_out() -> None:
    from truck_lanes.render import record_episode

    with pytest.raises(ValueError, match="render policy=scripted or a model"):
        record_episode("crossing", make_policy("reference", "crossing"))
    frames, summary = record_episode("crossing", make_policy("scripted", "crossing"), seed=3)
    assert len(frames) == summary.steps + 1 and not summary.collision
