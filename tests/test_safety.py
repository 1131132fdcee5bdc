"""The rule layer (``safety=rules``): what it vetoes, what it lets through, and that it costs
the safe drivers nothing; the modes' wiring (docs/safety.md)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import truck_lanes  # noqa: F401
from truck_lanes.envs.evaluation import evaluate
from truck_lanes.envs.policies import ReferencePolicy, make_policy
from truck_lanes.envs.safety import SafetyLayer, SafetyParams, SafetyWrapper, safe_actions
from truck_lanes.envs.truck_env import make_sim_params
from truck_lanes.sim.shield import HEADWAY, LANE_GAP, OFF_ROAD, OK, ONCOMING

from .scenes import ROWS, scene, sim_with

LEFT = {"agent1": 1, "agent2": 4}


def verdict(sim, agent: str, action: int) -> tuple[int, int]:
    safe, code = safe_actions(agent, np.array([action]), sim, ROWS, SafetyParams())
    return int(safe[0]), int(code[0])


@pytest.mark.parametrize("agent", ["agent1", "agent2"])
def test_a_change_off_the_road_becomes_stay(agent: str) -> None:
    sim = sim_with(scene([], ego_lane=2))
    assert verdict(sim, agent, LEFT[agent]) == (0, OFF_ROAD)


@pytest.mark.parametrize("agent", ["agent1", "agent2"])
def test_a_change_next_to_a_car_alongside_becomes_stay(agent: str) -> None:
    sim = sim_with(scene([(3.0, 2, 25.0)]))
    assert verdict(sim, agent, LEFT[agent]) == (0, LANE_GAP)


def test_a_change_in_front_of_a_fast_close_follower_becomes_stay() -> None:
    # 30 m/s, 12 m behind the truck's rear: it would brake harder than b_safe.
    sim = sim_with(scene([(-8.25 - 12.0 - 2.4, 2, 30.0)]))
    assert verdict(sim, "agent1", 1) == (0, LANE_GAP)


@pytest.mark.parametrize("agent", ["agent1", "agent2"])
def test_a_safe_change_goes_through(agent: str) -> None:
    sim = sim_with(scene([(60.0, 1, 18.0), (-60.0, 0, 28.0)]))
    assert verdict(sim, agent, LEFT[agent]) == (LEFT[agent], OK)


def overtake_sim(oncoming_x: float | None, lead_x: float = 8.25 + 50.0 + 2.4):
    cars = [(lead_x, 0, 20.0)]
    directions = [1.0]
    if oncoming_x is not None:
        cars.append((oncoming_x, 1, 20.0))
        directions.append(-1.0)
    params = make_sim_params("overtake")
    sc = scene(cars, ego_lane=0, ego_speed=20.0, directions=directions)
    return sim_with(sc, params, n_slots=3)


@pytest.mark.parametrize("agent", ["agent1", "agent2"])
def test_a_pull_out_with_an_oncoming_car_too_close_becomes_stay(agent: str) -> None:
    # Closing at 40 m/s from 400 m: they meet in 10 s; a pass at 20 m/s takes far longer.
    assert verdict(overtake_sim(400.0), agent, LEFT[agent]) == (0, ONCOMING)


def test_a_pull_out_with_the_oncoming_lane_clear_goes_through() -> None:
    # Beyond the 1,000 m sensor range, or none at all.
    assert verdict(overtake_sim(1500.0), "agent1", 1) == (1, OK)
    assert verdict(overtake_sim(None), "agent2", 4) == (4, OK)


def test_the_layer_senses_only_its_range() -> None:
    # 900 m away: seen with the 1,000 m default, not with a 200 m sensor.
    sim = overtake_sim(900.0)
    seen = safe_actions("agent1", np.array([1]), sim, ROWS, SafetyParams())[1][0]
    short = safe_actions("agent1", np.array([1]), sim, ROWS, SafetyParams(sensor_range=200.0))
    assert seen == ONCOMING and short[1][0] == OK


def test_agent2_accelerating_into_a_close_leader_gets_the_idm_braking() -> None:
    # 20 m behind a car at 20 m/s while at 25 m/s: the IDM brakes hard, so brake9.
    sim = sim_with(scene([(8.25 + 20.0 + 2.4, 1, 20.0)]))
    assert verdict(sim, "agent2", 3) == (2, HEADWAY)
    # Far behind a car at the same speed: the IDM brakes gently, so brake2 (from accel2).
    sim = sim_with(scene([(8.25 + 36.0 + 2.4, 1, 25.0)]))
    assert verdict(sim, "agent2", 3) == (1, HEADWAY)
    # Braking harder than the IDM is left alone; so is any action on a free road.
    assert verdict(sim_with(scene([(8.25 + 20.0 + 2.4, 1, 20.0)])), "agent2", 2) == (2, OK)
    assert verdict(sim_with(scene([])), "agent2", 3) == (3, OK)


def test_the_reference_drivers_safe_change_is_left_alone() -> None:
    # A slow car ahead, the left lane free: MOBIL changes left, and the layer agrees.
    sim = sim_with(scene([(45.0, 1, 18.0), (-70.0, 2, 26.0)]))
    obs = sim.observe(ROWS)
    ref = ReferencePolicy()
    assert ref.act(obs, sim, ROWS)[0] == 1
    layer = SafetyLayer(ReferencePolicy(), mode="rules")
    assert layer.act(obs, sim, ROWS)[0] == 1
    assert sum(int(c.sum()) for c in layer.interventions.counts.values()) == 0


@pytest.mark.parametrize("mode", ["rules", "on"])
@pytest.mark.parametrize("scenario", ["highway", "overtake"])
@pytest.mark.parametrize("name", ["reference", "stay"])
def test_reference_and_stay_keep_their_collision_free_rate(
    scenario: str, name: str, mode: str
) -> None:
    plain = evaluate(make_policy(name, scenario), scenario, 100)
    layer = SafetyLayer(make_policy(name, scenario), mode=mode)
    shielded = evaluate(layer, scenario, 100)
    assert shielded.collision_free >= plain.collision_free == 1.0
    assert shielded.performance_index == pytest.approx(plain.performance_index)
    assert sum(shielded.interventions.values()) == 0.0


def test_the_layer_makes_random_agent1_collision_free() -> None:
    # Agent1's speed is the IDM's: every crash of a random Agent1 is a lane change.
    rand = make_policy("random", "highway", "agent1")
    r = evaluate(SafetyLayer(rand, mode="rules"), "highway", 100)
    assert r.collision_free == 1.0
    assert r.interventions["off_road"] > 0 and r.interventions["lane_gap"] > 0


def test_wrapper_vetoes_and_reports_in_info() -> None:
    env = SafetyWrapper(gym.make("TruckHighway-v0", agent="agent2"), mode="rules")
    env.reset(seed=0)
    env.unwrapped.sim.load(0, scene([], ego_lane=2))  # type: ignore[attr-defined]
    _, _, terminated, _, info = env.step(4)
    assert not terminated
    assert info["safety"]["intervention"] == "off_road"
    assert info["safety"]["action"] == 0
    assert info["safety"]["counts"]["off_road"] == 1
    assert info["rewards"]["lane_change"] == 0.0
    _, _, _, _, info = env.step(0)
    assert info["safety"]["intervention"] == ""
    with pytest.raises(ValueError, match="not in the action space"):
        env.step(6)


def test_wrapper_needs_a_truck_env() -> None:
    with pytest.raises(ValueError, match="truck_lanes env"):
        SafetyWrapper(gym.make("CartPole-v1"))  # type: ignore[arg-type]


def test_bad_threshold_names_the_field() -> None:
    with pytest.raises(ValueError, match=r"safety\.min_gap=-1"):
        SafetyParams(min_gap=-1.0)


@pytest.mark.parametrize(
    ("mode", "name", "kind"), [("rules", "+rules", "off_road"), ("on", "+shield", "replaced")]
)
def test_evaluate_cli_safety_modes_report_interventions(tmp_path, mode, name, kind) -> None:
    import pandas as pd

    from truck_lanes.evaluate import EvaluateConfig, run

    cfg = EvaluateConfig(
        policy="random", agent="agent1", n_episodes=10, out_dir=str(tmp_path), progress=False
    )
    cfg.safety = mode
    result = run(cfg)
    assert result.policy == "random-agent1" + name and result.collision_free == 1.0
    (path,) = [p for p in tmp_path.glob("eval_*.csv") if not p.stem.endswith("_episodes")]
    summary = pd.read_csv(path)
    assert summary.loc[0, "safety"] == mode
    assert summary.loc[0, f"interventions/{kind}"] == result.interventions[kind] > 0


def test_evaluate_cli_names_a_bad_safety_mode(tmp_path) -> None:
    from truck_lanes.evaluate import EvaluateConfig, run

    cfg = EvaluateConfig(policy="stay", n_episodes=1, out_dir=str(tmp_path), safety="yes")
    with pytest.raises(ValueError, match="safety='yes' is not allowed: choose one of off"):
        run(cfg)


def test_training_env_is_shielded_in_the_chosen_mode() -> None:
    from truck_lanes.agents.config import RunConfig
    from truck_lanes.agents.training import make_env

    for mode in ("on", "rules"):
        env = make_env(RunConfig(safety=mode))
        assert isinstance(env, SafetyWrapper) and env.mode == mode
    assert not isinstance(make_env(RunConfig()), SafetyWrapper)
    # Runs stored before the modes: false/true read as off/rules.
    assert (RunConfig(safety="False").safety, RunConfig(safety="True").safety) == ("off", "rules")
    with pytest.raises(ValueError, match="safety='shield' is not allowed"):
        RunConfig(safety="shield")
