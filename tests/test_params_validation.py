"""Parameters are checked where they enter (docs/runs.md, "Errors"): type and range of each field.

The parametrized cases are the inputs that were accepted, or failed far from their cause,
before the checks. The property test feeds random parameter trees and actions to the env:
each must fail at construction with a named error, or run an episode that ends within its
time limit with finite rewards and observations inside the observation space.
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import truck_lanes  # noqa: F401
from truck_lanes.envs.truck_env import RewardParams
from truck_lanes.sim.params import ParamError, SimParams


@pytest.fixture(autouse=True)
def _subnormals_on():
    """hypothesis draws subnormal floats; an in-process training run (other test modules)
    may have left torch's flush-to-zero on for the whole process."""
    import torch

    torch.set_flush_denormal(False)


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"sim": {"decision_interval": 0}}, "sim.decision_interval=0"),
        ({"sim": {"scenario": {"n_lanes": 2.5}}}, "scenario.n_lanes=2.5 must be an integer"),
        ({"sim": {"scenario": {"lane_width": -3.5}}}, "scenario.lane_width=-3.5"),
        ({"reward": {"collision": math.nan}}, "reward.collision=nan"),
        ({"reward": {"progress_scale": 0}}, "reward.progress_scale=0"),
        ({"sim": {"obs_distance": 0}}, "sim.obs_distance=0"),
        ({"sim": {"dt": "0.1"}}, "sim.dt='0.1' must be a number"),
        ({"reward": {"collision": "x"}}, "reward.collision='x' must be a number"),
        ({"sim": {"idm": 5}}, "sim.idm=5 must be a mapping of IDMParams fields"),
        ({"reward": 5}, "reward=5 must be a RewardParams or a mapping"),
        ({"sim": 5}, "sim=5 must be a SimParams or a mapping"),
        ({"sim": {"obs_speed": 5.0}}, "sim.obs_speed=5.0"),
        ({"sim": {"traffic": {"fast_range": [30.0]}}}, "traffic.fast_range"),
        ({"sim": {"truck": {"width": 0}}}, "body.width=0"),
    ],
)
def test_bad_parameters_fail_at_construction_naming_the_field(kwargs, named) -> None:
    with pytest.raises((ParamError, TypeError)) as info:
        gym.make("TruckHighway-v0", **kwargs)
    assert named in str(info.value)


def _default_tree() -> dict:
    return dataclasses.asdict(SimParams())


def _number(lo: float, hi: float) -> st.SearchStrategy:
    """Mostly values in [lo, hi], sometimes something invalid."""
    return st.one_of(
        st.floats(lo, hi, allow_nan=False),
        st.floats(lo, hi, allow_nan=False),
        st.floats(lo, hi, allow_nan=False),
        st.sampled_from([0.0, -1.0, math.nan, math.inf, "1.0", None, True]),
    )


# The fields that change what an episode does, each with a plausible range.
SIM_FIELDS = {
    ("idm", "T"): _number(0.5, 3.0),
    ("idm", "a"): _number(0.3, 2.0),
    ("idm", "b"): _number(1.0, 4.0),
    ("idm", "d0"): _number(0.0, 5.0),
    ("mobil", "politeness"): _number(0.0, 1.0),
    ("mobil", "b_safe"): _number(2.0, 8.0),
    ("scenario", "n_lanes"): st.one_of(st.integers(-1, 5), st.sampled_from([2.5, "3"])),
    ("scenario", "lane_width"): _number(3.0, 4.5),
    ("scenario", "n_cars"): st.one_of(st.integers(0, 9)),
    ("scenario", "ego_speed"): _number(10.0, 25.0),
    ("scenario", "d_max"): _number(100.0, 1500.0),
    ("scenario", "max_duration"): _number(20.0, 300.0),
    ("traffic", "ramp_length"): _number(0.0, 50.0),
    ("lateral", "max_steer"): _number(0.1, 1.0),
    ("lateral", "k_far"): _number(0.0, 1.0),
    (None, "dt"): st.one_of(st.sampled_from([0.1, 0.05, 0.2, 0.0, "0.1"]), _number(0.01, 0.1)),
    (None, "decision_interval"): st.sampled_from([1.0, 0.5, 2.0, 0.0, -1.0, 0.33]),
    (None, "obs_distance"): st.one_of(st.none(), _number(50.0, 1500.0)),
    (None, "obs_speed"): _number(10.0, 60.0),
    (None, "near_distance"): _number(0.0, 10.0),
    (None, "obs_lane_flags"): st.sampled_from(["setpoint", "front_axle", "rear"]),
}
REWARD_FIELDS = {f.name: _number(-20.0, 50.0) for f in dataclasses.fields(RewardParams)}


@st.composite
def parameter_trees(draw) -> tuple[str, str, dict, dict]:
    scenario = draw(st.sampled_from(["highway", "overtake"]))
    agent = draw(st.sampled_from(["agent1", "agent2"]))
    sim: dict = {}
    keys = draw(st.lists(st.sampled_from(sorted(SIM_FIELDS, key=str)), max_size=4, unique=True))
    for group, name in keys:
        value = draw(SIM_FIELDS[(group, name)])
        if group is None:
            sim[name] = value
        else:
            sim.setdefault(group, {})[name] = value
    reward_keys = draw(st.lists(st.sampled_from(sorted(REWARD_FIELDS)), max_size=2, unique=True))
    reward = {k: draw(REWARD_FIELDS[k]) for k in reward_keys}
    return scenario, agent, sim, reward


@settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)
@given(tree=parameter_trees(), actions=st.lists(st.integers(0, 5), min_size=1, max_size=50))
def test_random_parameter_trees_fail_at_construction_or_run_a_sane_episode(tree, actions) -> None:
    scenario, agent, sim, reward = tree
    env_id = {"highway": "TruckHighway-v0", "overtake": "TruckOvertake-v0"}[scenario]
    try:
        env = gym.make(env_id, agent=agent, sim=sim, reward=reward)
    except (ParamError, TypeError) as exc:
        # A named error: "<group>.<field>=<value> ..." or "sim=..."/"reward=...".
        assert "=" in str(exc) and any(s in str(exc) for s in ("sim", "reward", ".")), exc
        return
    params = env.unwrapped.params  # type: ignore[attr-defined]
    n_actions = int(env.action_space.n)  # type: ignore[attr-defined]
    max_steps = math.ceil(params.scenario.max_duration / params.decision_interval) + 1
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    done, steps, i = False, 0, 0
    while not done:
        a = actions[i % len(actions)] % n_actions
        i += 1
        obs, r, terminated, truncated, _ = env.step(a)
        steps += 1
        assert math.isfinite(r), (r, sim, reward)
        assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs), (obs, sim)
        done = terminated or truncated
        assert steps <= max_steps, f"episode runs past its time limit: {sim}"
    env.close()
