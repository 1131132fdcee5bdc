"""Situations outside the training distribution (docs/environments.md).

Each variant is checked to be what its name says, on the initial states of many seeds, and
the training generator is checked never to produce it on the same seeds.
"""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest

import truck_lanes  # noqa: F401  (registers the ids)
from truck_lanes.envs import VARIANTS, make_policy, make_sim_params
from truck_lanes.envs.evaluation import EVAL_SEED_BASE, run_episodes
from truck_lanes.evaluate import EvaluateConfig
from truck_lanes.evaluate import run as evaluate_run
from truck_lanes.render import RenderConfig, render
from truck_lanes.sim.params import ParamError, SimParams
from truck_lanes.sim.scenario import Scenario, generate
from truck_lanes.sim.trajectory import n_segments

N_SEEDS = 400
TRAIN_MAX = 33.3
"""The fastest desired speed of the paper's traffic [m/s]."""
OVERTAKE_MAX = 23.6
"""The fastest desired speed of any car of the overtaking case [m/s]."""


def draws(scenario: str, variant: str = "train", n: int = N_SEEDS) -> list[Scenario]:
    """Initial states of the first ``n`` evaluation seeds."""
    params = make_sim_params(scenario, None, variant)
    k = n_segments(params.traffic, 2000.0)
    return [generate(np.random.default_rng(EVAL_SEED_BASE + i), params, k) for i in range(n)]


def gaps_ahead(sc: Scenario, params: SimParams) -> np.ndarray:
    """Bumper gap from the ego's front to each car's rear [m]."""
    return sc.car_x - 0.5 * params.car.length - (sc.ego_x + 0.5 * params.truck.length)


def test_the_variants_of_each_case_are_named_with_train_first() -> None:
    assert VARIANTS == {
        "highway": ("train", "standstill", "fast_cars"),
        "overtake": ("train", "fast_oncoming", "oncoming_platoon"),
        "crossing": ("train",),
    }


def test_the_training_highway_never_has_a_stopped_car_or_a_car_above_33_3() -> None:
    for sc in draws("highway"):
        assert sc.traj_speeds.min() >= 16.7
        assert sc.traj_speeds.max() <= TRAIN_MAX
        behind = sc.car_x < 0
        assert sc.traj_speeds[~behind].max(initial=0.0) <= 23.6
        assert np.all(np.abs(sc.car_x) <= 100.0)


def test_the_training_overtake_has_two_oncoming_cars_never_above_23_6() -> None:
    for sc in draws("overtake"):
        assert (sc.car_dir < 0).sum() == 2
        assert sc.traj_speeds.max() <= OVERTAKE_MAX


def test_standstill_puts_one_car_with_zero_speed_150_to_400_m_ahead_in_the_truck_lane() -> None:
    params = make_sim_params("highway", None, "standstill")
    gaps = []
    for sc in draws("highway", "standstill"):
        stopped = np.all(sc.traj_speeds == 0.0, axis=1)
        assert stopped.sum() == 1
        (j,) = np.nonzero(stopped)[0]
        assert sc.car_lane[j] == sc.ego_lane and sc.car_speed[j] == 0.0
        gaps.append(gaps_ahead(sc, params)[j])
        # The other seven are the training traffic.
        assert len(sc.car_x) == 8
        assert sc.traj_speeds[~stopped].min() >= 16.7
    assert min(gaps) >= 150.0 and max(gaps) <= 400.0
    assert max(gaps) - min(gaps) > 200.0  # spread over the range, not one spot


def test_the_stopped_car_stays_put_while_the_truck_closes_in() -> None:
    env = gym.make("TruckHighway-v0", agent="agent2", variant="standstill")
    env.reset(seed=EVAL_SEED_BASE)
    sim = env.unwrapped.sim  # type: ignore[attr-defined]
    (slots,) = np.nonzero(np.all(sim.speeds[0, 1:] == 0.0, axis=1))
    slot = 1 + int(slots[0])
    x0 = sim.vehicle(0, slot).x
    for _ in range(4):
        env.step(0)
    car = sim.vehicle(0, slot)
    assert car.x == x0 and car.speed == 0.0
    env.close()


def test_fast_cars_come_from_behind_above_the_training_max_up_to_1_5_times_it() -> None:
    fastest = 0.0
    for sc in draws("highway", "fast_cars"):
        behind = sc.car_x < 0
        if behind.any():
            assert sc.traj_speeds[behind].min() >= TRAIN_MAX
            assert sc.traj_speeds[behind].max() <= 1.5 * TRAIN_MAX + 1e-9
            fastest = max(fastest, sc.traj_speeds[behind].max())
        assert sc.traj_speeds[~behind].max(initial=0.0) <= 23.6  # cars ahead as in training
    assert fastest > 1.4 * TRAIN_MAX


def test_fast_cars_never_rear_end_the_reference_in_the_first_seconds() -> None:
    # With training's 9 m/s² rejection rule, 5 of these 200 starts ended so within 3 s.
    params = make_sim_params("highway", None, "fast_cars")
    ep = run_episodes(make_policy("reference", "highway"), params, EVAL_SEED_BASE + np.arange(200))
    assert not np.any(ep.collided & (ep.distance < 100.0))


def test_fast_oncoming_cars_are_faster_than_any_car_of_training() -> None:
    for sc in draws("overtake", "fast_oncoming"):
        oncoming = sc.car_dir < 0
        assert oncoming.sum() == 2
        assert sc.traj_speeds[oncoming].min() > OVERTAKE_MAX
        assert sc.traj_speeds[~oncoming].max() <= OVERTAKE_MAX


def test_oncoming_platoon_is_five_cars_15_to_40_m_apart() -> None:
    params = make_sim_params("overtake", None, "oncoming_platoon")
    for sc in draws("overtake", "oncoming_platoon"):
        oncoming = sc.car_dir < 0
        assert oncoming.sum() == 5
        x = np.sort(sc.car_x[oncoming])
        bumper = np.diff(x) - params.car.length
        assert np.all(bumper >= 15.0 - 1e-9) and np.all(bumper <= 40.0 + 1e-9)
        head = gaps_ahead(sc, params)[oncoming].min()
        assert 300.0 <= head <= 1100.0


def test_the_training_overtake_never_has_oncoming_cars_closer_than_25_m_apart() -> None:
    car_len = make_sim_params("overtake").car.length
    for sc in draws("overtake"):
        x = np.sort(sc.car_x[sc.car_dir < 0])
        assert np.diff(x)[0] - car_len >= 25.0


@pytest.mark.parametrize(
    ("env_id", "variant", "allowed"),
    [
        ("TruckHighway-v0", "fast_oncoming", "train, standstill, fast_cars"),
        ("TruckOvertake-v0", "standstill", "train, fast_oncoming, oncoming_platoon"),
        ("TruckHighway-v0", "Standstill", "train, standstill, fast_cars"),
    ],
)
def test_a_variant_the_case_lacks_is_refused_naming_the_allowed(
    env_id: str, variant: str, allowed: str
) -> None:
    with pytest.raises(ParamError, match=f"variant='{variant}'.*{allowed}"):
        gym.make(env_id, variant=variant)


def test_stopped_car_and_platoon_fields_belong_to_their_case() -> None:
    with pytest.raises(ParamError, match=r"scenario\.stopped_gap"):
        make_sim_params("overtake", {"scenario": {"stopped_gap": (150.0, 400.0)}})
    with pytest.raises(ParamError, match=r"scenario\.platoon_gap"):
        make_sim_params("highway", {"scenario": {"platoon_gap": (15.0, 40.0)}})
    with pytest.raises(ParamError, match=r"scenario\.n_cars"):
        make_sim_params("overtake", {"scenario": {"n_cars": 5}})


def test_the_variant_applies_on_top_of_sim_overrides() -> None:
    p = make_sim_params("highway", {"idm": {"T": 1.2}}, "fast_cars")
    assert p.idm.T == 1.2 and p.traffic.fast_range == (33.3, 1.5 * 33.3)
    assert make_sim_params("highway", p, "train") is p


@pytest.mark.parametrize("cli", ["evaluate", "render"])
def test_the_clis_refuse_an_unknown_variant_naming_the_allowed(cli: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    match = "variant='standstil' is not allowed for env=highway: choose one of train, standstill"
    with pytest.raises(ValueError, match=match):
        if cli == "evaluate":
            evaluate_run(EvaluateConfig(variant="standstil", out=str(tmp_path / "e.csv")))
        else:
            render(RenderConfig(variant="standstil", out=str(tmp_path / "e.gif")))


def test_evaluate_runs_a_variant_and_records_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    def run(variant: str) -> tuple[float, str]:
        out = tmp_path / f"{variant}.csv"
        result = evaluate_run(
            EvaluateConfig(env="highway", variant=variant, n_episodes=4, out=str(out))
        )
        (row,) = csv.DictReader(out.open())
        return result.mean_speed, row["variant"]

    stopped, recorded = run("standstill")
    assert recorded == "standstill"
    # The reference driver is slowed by the stopped car on the same four seeds.
    assert stopped < run("train")[0] - 1.0
