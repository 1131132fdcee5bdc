"""Envs 0.2: s2/s3 from the setpoint lane, 1,000 m of sight when overtaking, one decision step.

See docs/environments.md, "Observation" and "Version History".
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import truck_lanes  # noqa: F401
from truck_lanes.envs import TruckEnv
from truck_lanes.sim.layout import E_LANE, E_NEAR_COUNT, E_SET, V_DIR, V_X

from .scenes import scene

V0_1 = {"obs_lane_flags": "front_axle", "obs_distance": 200.0}
"""The envs 0.1 observation, as explicit options."""

GOLDEN = Path(__file__).parent / "data" / "obs_v0_1.npz"
"""Observations recorded with envs 0.1 (commit 7482f91) under seeded random actions."""


def loaded(
    env_id: str,
    cars: list[tuple[float, int, float]],
    sim: dict | None = None,
    agent: str = "agent2",
    **kw: object,
) -> TruckEnv:
    env = gym.make(env_id, agent=agent, sim=sim or {}).unwrapped
    env.reset(seed=0)
    env.sim.load(0, scene(cars, **kw))  # type: ignore[arg-type]
    return env


@pytest.mark.parametrize("speed", [15.0, 20.0, 25.0])
@pytest.mark.parametrize("dt", [0.1, 0.05, 0.01])
def test_after_a_left_press_from_the_middle_lane_s2_is_0_wherever_the_axle_is(
    speed: float, dt: float
) -> None:
    env = loaded("TruckHighway-v0", [(150.0, 0, 25.0)], sim={"dt": dt}, ego_speed=speed)
    obs, *_, info = env.step(4)  # left, 1 -> 2
    assert obs[1] == 0.0 and obs[2] == 1.0
    assert info["setpoint_lane"] == 2
    # A reversal: back to the middle lane, both neighbours exist again.
    obs, *_ = env.step(5)
    assert obs[1] == 1.0 and obs[2] == 1.0
    # A double change from the right lane: the second press's observation says "no lane
    # left" although the front axle may still be in the middle lane.
    env = loaded("TruckHighway-v0", [(150.0, 1, 25.0)], sim={"dt": dt}, ego_lane=0, ego_speed=speed)
    env.step(4)
    obs, *_ = env.step(4)
    assert obs[1] == 0.0 and obs[2] == 1.0


def double_change(sim: dict, cars: list[tuple[float, int, float]]) -> tuple[TruckEnv, np.ndarray]:
    """Two left presses from the right lane at 25 m/s; the front axle is still in lane 1."""
    env = loaded("TruckHighway-v0", cars, sim=sim, ego_lane=0)
    env.step(4)
    obs, *_ = env.step(4)
    assert env.sim.ego[0, E_LANE] == 1 and env.sim.ego[0, E_SET] == 2
    return env, obs


def test_the_front_axle_rule_still_shows_the_old_lane_one_decision_after_a_press() -> None:
    # The 0.1 behaviour that made the agents leave the road: in a double change at 25 m/s
    # and dt = 0.1 s, the front axle has not crossed one second after the second press.
    _, obs = double_change(V0_1, [(150.0, 1, 25.0)])
    assert obs[1] == 1.0  # "a lane exists left": one more press would leave the road


def test_lane_offsets_stay_relative_to_the_front_axle_lane() -> None:
    # A car in lane 2, the setpoint lane: one lane to the left of the axle's lane 1.
    _, obs = double_change({}, [(80.0, 2, 25.0)])
    assert obs[5] == 0.5


def test_overtaking_oncoming_cars_are_in_sight_at_the_start_in_most_episodes() -> None:
    def in_sight(sim: dict) -> tuple[float, float]:
        env = gym.make("TruckOvertake-v0", sim=sim).unwrapped
        any_seen = all_seen = 0
        n = 300
        for seed in range(n):
            obs, _ = env.reset(seed=seed)
            oncoming = env.sim.veh[0, 1:, V_DIR] < 0
            # Slots sorted by |Δs|; an oncoming car in sight has |Δs/Δs_max| < 1.
            slots = obs[3:].reshape(8, 3)
            seen = np.abs(slots[:, 0]) < 1.0
            n_seen = int(np.sum(seen & (slots[:, 1] < -0.5)))  # oncoming: Δv < -25/33.3
            assert n_seen <= int(oncoming.sum())
            any_seen += n_seen >= 1
            all_seen += n_seen == int(oncoming.sum())
        return any_seen / n, all_seen / n

    any_02, all_02 = in_sight({})
    assert any_02 > 0.95 and all_02 > 0.6
    any_01, _ = in_sight(V0_1)
    assert any_01 == 0.0  # 300-1,100 m ahead: never within 200 m at the start


def test_the_0_1_options_give_the_0_1_observations_bit_for_bit() -> None:
    golden = np.load(GOLDEN)
    for env_id in ("TruckHighway-v0", "TruckOvertake-v0"):
        for agent in ("agent1", "agent2"):
            key = f"{env_id}_{agent}"
            actions, expected = golden[key + "_actions"], golden[key + "_obs"]
            env = gym.make(env_id, agent=agent, sim=V0_1)
            seed = 0
            obs, _ = env.reset(seed=seed)
            got = []
            for a in actions:
                got.append(obs)
                if a < 0:  # the recorded episode ended here
                    seed += 1
                    obs, _ = env.reset(seed=seed)
                    continue
                obs, *_ = env.step(int(a))
            assert np.array_equal(np.array(got), expected), key


def test_an_off_road_press_right_after_a_near_collision_is_not_charged_near_collision() -> None:
    # Ego in the left lane at 25 m/s, a car 4 m ahead (bumper to bumper) at the same speed:
    # a near collision in the first decision. Then a left press leaves the road.
    half = 0.5 * (16.5 + 4.8)
    env = loaded("TruckHighway-v0", [(half + 4.0, 2, 25.0)], ego_lane=2)
    _, r, term, _, info = env.step(0)  # keep speed
    assert not term and info["rewards"]["near_collision"] == -10.0
    _, r, term, _, info = env.step(4)  # left, off the road
    assert term and info["off_road"]
    assert info["rewards"]["near_collision"] == 0.0
    assert r == pytest.approx(-10.0 - 1.0)
    # The harness counts near collisions from the same flag: one, as the env charged.
    assert env.sim.ego[0, E_NEAR_COUNT] == 1.0
    assert env.sim.veh[0, 1, V_X] > half  # nothing moved through the car
