"""Physical scenarios: IDM, the lateral controller, the trailer, MOBIL, cut-ins."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from truck_lanes.sim import SimParams
from truck_lanes.sim.idm import idm_acceleration
from truck_lanes.sim.layout import (
    E_PSI2,
    P_L1,
    P_L2,
    V_ACC,
    V_PSI,
    V_V,
    V_X,
    V_Y,
    front_axle,
)
from truck_lanes.sim.mobil import mobil_gain

from .scenes import ROWS, decide, fine_steps, scene, sim_with

IDM = SimParams().idm
W = SimParams().scenario.lane_width


def idm(v: float, v0: float, gap: float = 0.0, dv: float = 0.0, leader: bool = False) -> float:
    return idm_acceleration(
        v, v0, gap, dv, leader, IDM.d0, IDM.T, IDM.a, IDM.b, IDM.delta, IDM.a_min
    )


def test_idm_free_road_limits() -> None:
    assert idm(0.0, 25.0) == pytest.approx(IDM.a)
    assert idm(25.0, 25.0) == pytest.approx(0.0)
    assert idm(33.0, 16.7) == IDM.a_min  # far above the desired speed: clipped hard braking
    assert idm(20.0, 25.0, gap=-0.5, leader=True) == IDM.a_min  # overlapping bodies


def test_idm_car_stops_about_d0_behind_a_stopped_obstacle() -> None:
    # Lane 0: a stopped car at x = 150 m and a follower at 20 m/s; the ego far away.
    sc = scene([(150.0, 0, 0.0), (0.0, 0, 20.0)], ego_lane=2, desired=[0.0, 20.0])
    sc = type(sc)(**{**sc.__dict__, "ego_x": 2000.0})
    sim = sim_with(sc, n_slots=2)
    car_len = SimParams().car.length
    gaps = []
    for veh, _ in fine_steps(sim, 90.0):
        gaps.append(veh[1, V_X] - veh[2, V_X] - car_len)
    assert min(gaps) > 0.0, "the follower overlapped the obstacle"
    assert sim.veh[0, 2, V_V] < 0.05
    assert gaps[-1] == pytest.approx(IDM.d0, abs=0.5)
    assert sim.veh[0, 1, V_X] == 150.0  # the obstacle never moved


def lane_change_record(v: float, params: SimParams) -> tuple[np.ndarray, np.ndarray, list]:
    sim = sim_with(scene([(-5000.0, 0, 0.0)], ego_speed=v), params, n_slots=1)
    decide(sim, +1, accel=0.0)
    rec = fine_steps(sim, 10.0)
    t = np.arange(1, len(rec) + 1) * params.dt
    p = sim.p
    y_front = np.array([veh[0, V_Y] + p[P_L1] * math.sin(veh[0, V_PSI]) for veh, _ in rec])
    return t, y_front, rec


@pytest.mark.parametrize("v", [15.0, 20.0, 25.0])
def test_truck_lane_change_completes_in_2_to_3_s_without_overshoot(v: float) -> None:
    params = SimParams(dt=0.01)  # fine steps so the timing is resolved to 10 ms
    t, y_front, rec = lane_change_record(v, params)
    target = 2 * W
    heading = np.array([veh[0, V_PSI] for veh, _ in rec])
    ok = (np.abs(y_front - target) < 0.1) & (np.abs(heading) < 0.01)
    last_bad = np.nonzero(~ok)[0][-1]
    assert last_bad + 1 < len(t), "never settled"
    # Complete: from then on within 0.1 m and 0.01 rad (docs/simulator.md, lateral control).
    t_complete = t[last_bad + 1]
    assert 2.0 <= t_complete <= 3.0, f"lane change took {t_complete:.2f} s at {v} m/s"
    overshoot = y_front.max() - target
    assert overshoot < 0.1, f"front axle overshot the target centreline by {overshoot:.3f} m"
    # No overshoot into the next lane: the tractor stays below the far edge of lane 2.
    assert y_front.max() < 2.5 * W - SimParams().truck.width / 2


def test_lane_change_timing_does_not_depend_on_the_integration_step() -> None:
    _, coarse, _ = lane_change_record(20.0, SimParams(dt=0.1))
    _, fine, _ = lane_change_record(20.0, SimParams(dt=0.01))
    # Same path sampled at 1 s, up to the Euler error of the 0.1 s step: the controller
    # takes its derivatives on the measurement, so no step-size-dependent kick.
    assert coarse[9::10] == pytest.approx(fine[99::100], abs=0.2)
    assert coarse[-1] == pytest.approx(fine[-1], abs=0.01)


def test_trailer_follows_the_tractor() -> None:
    params = SimParams(dt=0.01)
    _, _, rec = lane_change_record(20.0, params)
    p = sim_with(scene([(-5000.0, 0, 0.0)]), params, n_slots=1).p
    trailer_y = np.array([veh[0, V_Y] - p[P_L2] * math.sin(ego[E_PSI2]) for veh, ego in rec])
    tractor_y = np.array([front_axle(veh[None], 0, p)[1] for veh, _ in rec])
    mid = len(rec) // 5  # 2 s in: the trailer axle lags behind the front axle
    assert trailer_y[mid] < tractor_y[mid] - 0.3
    assert trailer_y[-1] == pytest.approx(2 * W, abs=0.05)
    assert rec[-1][1][E_PSI2] == pytest.approx(0.0, abs=1e-3)
    # The trailer's heading never leads the tractor's in the same direction by more.
    psi1 = np.array([veh[0, V_PSI] for veh, _ in rec])
    psi2 = np.array([ego[E_PSI2] for _, ego in rec])
    assert np.max(np.abs(psi2)) <= np.max(np.abs(psi1)) + 1e-9


def mobil_choice(cars: list[tuple[float, int, float]], ego_lane: int = 1) -> int:
    sim = sim_with(scene(cars, ego_lane=ego_lane, ego_speed=25.0), n_slots=max(len(cars), 1))
    return int(sim.mobil(ROWS)[0])


def test_mobil_changes_left_when_own_lane_blocked_and_left_free() -> None:
    # A slow car 30 m ahead in lane 0; lane 1 free.
    assert mobil_choice([(30.0, 0, 17.0)], ego_lane=0) == +1


def test_mobil_stays_when_nothing_to_gain() -> None:
    assert mobil_choice([(150.0, 0, 25.0)], ego_lane=0) == 0


def test_mobil_refuses_when_new_follower_would_brake_harder_than_b_safe() -> None:
    cars = [(30.0, 0, 17.0), (-18.0, 1, 30.0)]  # a fast car close behind in the left lane
    assert mobil_choice(cars, ego_lane=0) == 0
    sim = sim_with(scene(cars, ego_lane=0), n_slots=2)
    safe, _ = mobil_gain(sim.veh, sim.ego, 0, 1, sim.p)
    assert not safe
    # The same follower further back brakes less than b_safe: the change goes ahead.
    assert mobil_choice([(30.0, 0, 17.0), (-70.0, 1, 30.0)], ego_lane=0) == +1


def test_mobil_picks_the_larger_gain_when_both_sides_qualify() -> None:
    slow_ahead = (30.0, 1, 17.0)
    # Right lane: free. Left lane: a car ahead that limits the gain.
    assert mobil_choice([slow_ahead, (60.0, 2, 21.0)]) == -1
    # Mirror image: left free, right limited.
    assert mobil_choice([slow_ahead, (60.0, 0, 21.0)]) == +1


def test_car_brakes_for_the_truck_cutting_in_ahead() -> None:
    # A car in lane 2, 10 m behind the truck's rear bumper, cruising at 25 m/s.
    truck_len = SimParams().truck.length
    car_x = -(truck_len / 2 + 10.0 + 2.4)

    def run(cut_in: bool) -> tuple[float, float]:
        sim = sim_with(scene([(car_x, 2, 25.0)], ego_speed=22.0), n_slots=1)
        decide(sim, +1 if cut_in else 0, accel=0.0)
        rec = fine_steps(sim, 3.0)
        return min(veh[1, V_ACC] for veh, _ in rec), rec[-1][0][1, V_V]

    min_acc_cut, _ = run(cut_in=True)
    min_acc_stay, _ = run(cut_in=False)
    assert min_acc_stay > -0.5  # the truck in its own lane does not bother the car
    assert min_acc_cut < -1.5  # the car brakes once the truck's body enters its lane


def test_packed_parameters_have_one_index_each() -> None:
    from truck_lanes.sim import layout
    from truck_lanes.sim.params import overtake_scenario

    names = {k: v for k, v in vars(layout).items() if k.startswith("P_") and k != "P_COLS"}
    # An alias (P_X = P_Y) would leave a slot without a name of its own and repeat an index.
    assert sorted(names.values()) == list(range(layout.P_COLS))
    # Every packed slot is read by a kernel (p[P_X]): a slot that nothing reads is dead.
    sources = "\n".join(f.read_text() for f in Path(layout.__file__).parent.glob("*.py"))
    assert [k for k in names if not re.search(rf"\[\s*{k}\s*\]", sources)] == []
    params = SimParams(scenario=overtake_scenario())
    p = layout.pack_params(params)
    assert p.shape == (layout.P_COLS,)
    assert p[layout.P_TRUCK_HW] == params.truck.width / 2
    assert p[layout.P_NSUB] == params.substeps == 10
    assert p[layout.P_OBS_DS] == 1000.0  # overtaking sees 1,000 m
    assert p[layout.P_OBS_SETPOINT] == 1.0
    assert (
        layout.pack_params(params.replace(obs_lane_flags="front_axle"))[layout.P_OBS_SETPOINT]
        == 0.0
    )


def test_observation_layout_is_the_envs_box_and_the_cnns_slices() -> None:
    from truck_lanes.agents.networks import N_EGO, N_VEHICLE_FEATURES
    from truck_lanes.envs.truck_env import observation_space
    from truck_lanes.sim import OBS_EGO, OBS_PER_VEHICLE, OBS_SIZE, OBS_VEHICLES, obs_slot

    assert OBS_SIZE == OBS_EGO + OBS_VEHICLES * OBS_PER_VEHICLE == 27
    assert [obs_slot(i) for i in range(OBS_VEHICLES)] == list(range(3, 27, 3))
    box = observation_space()
    assert box.shape == (OBS_SIZE,)
    assert list(box.low[:3]) == [0.0] * 3 and list(box.high[:3]) == [1.0] * 3
    assert list(box.low[obs_slot(7) :]) == [-1.0, -2.0, -1.0]
    assert (N_EGO, N_VEHICLE_FEATURES) == (OBS_EGO, OBS_PER_VEHICLE)


def test_ego_status_and_vehicle_views() -> None:
    sim = sim_with(scene([(60.0, 1, 20.0)]))
    st = sim.status(0)
    assert (st.lane, st.setpoint_lane, st.collided_with) == (1, 1, -1)
    assert not (st.done or st.collided or st.off_road or st.changing_lane)
    assert st.speed == pytest.approx(25.0)
    car = sim.vehicle(0, 1)
    assert (car.lane, car.oncoming, car.active) == (1, False, True)
    assert car.speed == pytest.approx(20.0)
    assert car.x - sim.ego_centre(0) == pytest.approx(60.0)
    with pytest.raises(ValueError, match="slot=0"):
        sim.vehicle(0, 0)
    decide(sim, lateral=1)
    sim.advance(ROWS)
    st = sim.status(0)
    assert st.setpoint_lane == 2 and st.changing_lane and st.time == pytest.approx(1.0)
    pose = sim.pose(0)
    assert pose.heading > 0.0 and pose.front_axle_y > pose.y  # turning left


def test_importing_the_sim_leaves_the_kernel_cache_alone() -> None:
    import subprocess
    import sys

    code = "import truck_lanes.sim, truck_lanes.sim._jit_cache as j; print(j._checked)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_cache_check_says_so_when_it_recompiles(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    from truck_lanes.sim import _jit_cache

    (tmp_path / "kernel.py").write_text("x = 1\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    (cache / "kernel.f-1.nbi").write_bytes(b"stale")
    monkeypatch.setattr(_jit_cache, "_HERE", tmp_path)
    monkeypatch.setattr(_jit_cache, "_checked", False)
    with caplog.at_level("WARNING", logger="truck_lanes.sim"):
        _jit_cache.ensure_fresh_cache()
        _jit_cache.ensure_fresh_cache()  # once per process
    assert len(caplog.records) == 1 and "compiling" in caplog.records[0].getMessage()
    assert not (cache / "kernel.f-1.nbi").exists()
    assert not _jit_cache.invalidate_stale_cache()  # sources unchanged: the cache stays
    (tmp_path / "kernel.py").write_text("x = 2\n")
    assert _jit_cache.invalidate_stale_cache()
