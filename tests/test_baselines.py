"""Baseline drivers: the oracle planner and the observation-only scripted drivers
(docs/baselines.md)."""

from __future__ import annotations

import numpy as np
import pytest

from truck_lanes.envs.actions import action_table, decide
from truck_lanes.envs.baselines import (
    LookaheadPlanner,
    PlannerParams,
    ScriptedDriver,
    ceiling_params,
)
from truck_lanes.envs.truck_env import make_sim_params
from truck_lanes.sim.layout import E_COLL, E_SET, V_X

from .scenes import ROWS, scene, sim_with

KEEP, BRAKE2, BRAKE9, ACCEL2, LEFT, RIGHT = range(6)


def blocked_scene():
    """A stopped car 45 m ahead, cars alongside on both sides: only braking hard saves it."""
    return scene(
        [(8.25 + 45.0 + 2.4, 1, 0.0), (0.0, 0, 25.0), (0.0, 2, 25.0)], desired=[0.0, 25.0, 25.0]
    )


@pytest.mark.parametrize("search", ["idm", "shield", "ceiling"])
def test_planner_brakes_when_braking_is_the_only_good_move(search: str) -> None:
    sim = sim_with(blocked_scene())
    params = ceiling_params(8.0) if search == "ceiling" else PlannerParams(search=search)
    planner = LookaheadPlanner("agent2", params)
    assert planner.act(sim.observe(ROWS), sim, ROWS)[0] == BRAKE9


@pytest.mark.parametrize("action", [KEEP, BRAKE2, LEFT, RIGHT])
def test_in_that_scene_every_other_move_crashes(action: int) -> None:
    # The premise of the test above, checked on the simulator itself.
    sim = sim_with(blocked_scene())
    table = action_table("agent2")
    crashed = False
    for t in range(8):
        a = action if t == 0 else KEEP
        lateral, accel = table.lateral[[a]], table.accel[[a]]
        # After the first decision, the IDM (which brakes up to 9 m/s²) drives.
        decide(sim, ROWS, lateral, accel, np.array([t > 0]))
        crashed |= bool(sim.ego[0, E_COLL])
    assert crashed


@pytest.mark.parametrize("search", ["idm", "shield", "ceiling"])
def test_planner_overtakes_when_the_oncoming_lane_is_clear(search: str) -> None:
    params = make_sim_params("overtake")
    sc = scene([(8.25 + 20.0 + 2.4, 0, 15.0)], ego_lane=0, ego_speed=15.0)
    sim = sim_with(sc, params, n_slots=3)
    pp = ceiling_params(15.0) if search == "ceiling" else PlannerParams(horizon=15.0, search=search)
    planner = LookaheadPlanner("agent2", pp)
    table = action_table("agent2")
    lanes = []
    for _ in range(30):
        a = planner.act(sim.observe(ROWS), sim, ROWS)
        decide(sim, ROWS, table.lateral[a], table.accel[a], table.use_idm[a])
        lanes.append(int(sim.ego[0, E_SET]))
        assert not sim.ego[0, E_COLL]
    # Out into the oncoming lane, past the car, and back.
    assert 1 in lanes and lanes[-1] == 0
    assert sim.veh[0, 0, 0] > sim.veh[0, 1, 0]


def drive(sim, planner: LookaheadPlanner, decisions: int) -> list[tuple[int, float, float]]:
    """Let ``planner`` drive, asserting that it never collides.

    Returns, per decision: the setpoint lane, the truck's position ahead of car 1, and the
    second car's ahead of the truck [m].
    """
    table = action_table("agent2")
    out = []
    for _ in range(decisions):
        a = planner.act(sim.observe(ROWS), sim, ROWS)
        decide(sim, ROWS, table.lateral[a], table.accel[a], table.use_idm[a])
        assert not sim.ego[0, E_COLL]
        x = sim.veh[0, :, V_X]
        out.append((int(sim.ego[0, E_SET]), float(x[0] - x[1]), float(x[2] - x[0])))
    return out


def test_ceiling_pulls_out_behind_a_car_that_the_old_pass_gives_up_on() -> None:
    # A car 40 m ahead at 22 m/s, the truck at 25 m/s, nothing oncoming. The close-up search
    # as it was changes back as soon as the car is 20 m ahead of the truck's front (before
    # the pass has begun), so its pull-outs look useless and it closes up behind the car;
    # the ceiling's pass goes on until the car is behind.
    params = make_sim_params("overtake")
    sc = scene([(8.25 + 40.0 + 2.4, 0, 22.0)], ego_lane=0, ego_speed=25.0)
    before = LookaheadPlanner("agent2", PlannerParams(horizon=15.0, search="shield"))
    old = drive(sim_with(sc, params, n_slots=3), before, 20)
    ceiling = LookaheadPlanner("agent2", ceiling_params(15.0))
    new = drive(sim_with(sc, params, n_slots=3), ceiling, 20)
    assert all(ahead < 0.0 for _, ahead, _ in old)
    # Out within a few decisions, and past the car within the 20.
    assert 1 in [lane for lane, _, _ in new[:8]]
    assert new[-1][1] > 0.0


def test_ceiling_waits_for_the_oncoming_car_and_then_passes() -> None:
    # A car at 15 m/s 20 m ahead, an oncoming car 400 m ahead at 25 m/s: a pass cannot end
    # before it arrives, so the truck stays in its lane until it has gone by, then passes.
    params = make_sim_params("overtake")
    sc = scene(
        [(8.25 + 20.0 + 2.4, 0, 15.0), (400.0, 1, 25.0)],
        ego_lane=0,
        ego_speed=15.0,
        directions=[1.0, -1.0],
    )
    path = drive(
        sim_with(sc, params, n_slots=3), LookaheadPlanner("agent2", ceiling_params(15.0)), 40
    )
    out = [i for i, (lane, _, _) in enumerate(path) if lane == 1]
    assert out, "it never pulled out"
    # The oncoming car (car 2) is behind the truck whenever the truck is out.
    assert all(path[i][2] < 0.0 for i in out)
    assert path[-1][0] == 0 and path[-1][1] > 0.0


def test_unknown_stranded_rule_is_named() -> None:
    with pytest.raises(ValueError, match=r"planner\.stranded='never' is not allowed"):
        PlannerParams(stranded="never")


def test_scripted_agent2_brakes_behind_a_close_slow_car() -> None:
    sim = sim_with(scene([(8.25 + 15.0 + 2.4, 1, 15.0)]))
    assert ScriptedDriver("agent2").act(sim.observe(ROWS), sim, ROWS)[0] == BRAKE9


def test_scripted_drivers_change_lanes_early_when_the_next_lane_is_clear() -> None:
    sim = sim_with(scene([(100.0, 1, 18.0)]))
    obs = sim.observe(ROWS)
    assert ScriptedDriver("agent2").act(obs, sim, ROWS)[0] in (LEFT, RIGHT)
    assert ScriptedDriver("agent1").act(obs, sim, ROWS)[0] in (1, 2)


def test_unknown_planner_search_is_named() -> None:
    with pytest.raises(ValueError, match=r"planner\.search='dfs' is not allowed"):
        PlannerParams(search="dfs")


def test_unknown_agent_is_named() -> None:
    with pytest.raises(ValueError, match="agent='agent3'"):
        LookaheadPlanner("agent3")
    with pytest.raises(ValueError, match="agent='agent3'"):
        ScriptedDriver("agent3")


def test_keep_reuses_rows_of_the_same_episodes_and_reads_old_csvs(tmp_path) -> None:
    import pandas as pd

    from experiments import baselines as bl

    csv = tmp_path / "baselines.csv"
    with pytest.raises(SystemExit, match="does not exist"):
        bl.kept_rows(csv, 1000, bl.EVAL_SEED_BASE)
    # A CSV written before the modes: safety True/False and "+safety" names, no seed_base.
    rows = [
        {"scenario": "overtake", "policy": p, "kind": "trained model", "safety": on,
         "episodes": n, "performance_index": 1.0, "ms_per_decision": float("nan")}
        for p, on, n in (
            ("0.2 agent2-cnn/seed0", False, 1000),
            ("0.2 agent2-cnn/seed0+safety", True, 1000),
            ("0.2 agent2-cnn/seed1", False, 200),
        )
    ]  # fmt: skip
    pd.DataFrame(rows).to_csv(csv, index=False)
    kept = bl.kept_rows(csv, 1000, bl.EVAL_SEED_BASE)
    assert sorted(kept) == [
        ("overtake", "0.2 agent2-cnn/seed0", "off"),
        ("overtake", "0.2 agent2-cnn/seed0+rules", "rules"),
    ]
    assert "ms_per_decision" not in kept["overtake", "0.2 agent2-cnn/seed0", "off"]
    assert bl.kept_rows(csv, 1000, 3_000_000_000) == {}


def test_variants_pool_their_seeds_per_mode() -> None:
    import pandas as pd

    from experiments import baselines as bl

    def model_row(policy: str, mode: str, fails: int, p: float) -> dict:
        suffix = {"off": "", "rules": "+rules", "on": "+shield"}[mode]
        return {
            "scenario": "overtake",
            "policy": policy + suffix,
            "kind": "trained model",
            "safety": mode,
            "collision_free_%": 100 - fails / 10,
            "collisions": fails,
            "off_road": 0,
            "performance_index": p,
        }

    df = pd.DataFrame(
        [
            model_row("0.2 agent2-cnn/seed0", "off", 10, 1.2),
            model_row("0.2 agent2-cnn/seed0", "on", 0, 1.2),
            model_row("0.2 agent2-cnn/seed1", "off", 30, 1.1),
            model_row("0.2 agent2-cnn/seed1", "on", 2, 1.0),
            model_row("0.2 agent1-cnn/seed0", "off", 1, 1.05),
            model_row("0.2 agent1-cnn/seed0", "on", 1, 1.01),
        ]
    )
    lines = bl.variant_lines({m: df[df["safety"] == m] for m in ("off", "on")})
    assert lines[0].startswith("- agent1-cnn (1 models): failed episodes 1 / 1")
    assert lines[1] == (
        "- agent2-cnn (2 models): failed episodes 40 / 2, collision-free 97.0–99.0 % / "
        "99.8–100.0 %, mean p̃ 1.150 / 1.100 (off / on)"
    )
