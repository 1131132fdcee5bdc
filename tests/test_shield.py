"""The lookahead shield (``safety=on``): what it lets through, what it forces, and that what it
calls safe survives its futures (docs/safety.md)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from truck_lanes.envs.actions import action_table
from truck_lanes.envs.safety import (
    FUTURES,
    LookaheadShield,
    SafetyLayer,
    SafetyParams,
    SafetyWrapper,
    safe_actions,
    shield_actions,
)
from truck_lanes.envs.truck_env import make_sim_params
from truck_lanes.sim.layout import E_COLL, E_OFF, E_SET, V_V, ego_extent
from truck_lanes.sim.leaders import ego_idm
from truck_lanes.sim.lookahead import bottom_speed
from truck_lanes.sim.shield import HEADWAY, LANE_GAP, ONCOMING
from truck_lanes.sim.validation import ParamError

from .scenes import ROWS, scene, sim_with

KEEP, BRAKE2, BRAKE9, ACCEL2, LEFT, RIGHT = range(6)
HALF = 8.25 + 2.4
"""Half the truck's length plus half a car's: a bumper gap g puts a car's centre at HALF + g."""


def overtake_sim(cars, directions, ego_lane=0, ego_speed=20.0, desired=None):
    sc = scene(cars, ego_lane=ego_lane, ego_speed=ego_speed, directions=directions, desired=desired)
    return sim_with(sc, make_sim_params("overtake"), n_slots=3)


def safe_set(sim, agent: str = "agent2") -> np.ndarray:
    n = len(action_table(agent).lateral)
    safe, _ = LookaheadShield(agent).check(sim, ROWS, np.arange(n)[None])
    return safe[0]


def rule_verdict(sim, action: int, agent: str = "agent2") -> int:
    return int(safe_actions(agent, np.array([action]), sim, ROWS, SafetyParams())[1][0])


class Stubborn:
    """Always the same action; optionally with fixed Q-values."""

    def __init__(self, action: int, agent: str = "agent2", q: np.ndarray | None = None):
        self.action, self.agent, self.name = action, agent, "stubborn"
        if q is not None:
            self.q_values = lambda obs: np.tile(q, (len(obs), 1))

    def act(self, obs, sim, rows):
        return np.full(len(rows), self.action, dtype=np.int64)


def drive(sim, policy, decisions: int) -> bool:
    """Run ``policy`` in ``sim``; True if the ego collided or left the road."""
    table = action_table(policy.agent)
    for _ in range(decisions):
        a = policy.act(sim.observe(ROWS), sim, ROWS)
        sim.command(ROWS, table.lateral[a], table.accel[a], table.use_idm[a])
        sim.advance(ROWS)
        if sim.ego[0, E_COLL] or sim.ego[0, E_OFF]:
            return True
    return False


def test_closing_slowly_on_a_leader_may_still_accelerate() -> None:
    # 56 m behind a car 0.9 m/s slower: the rule layer brakes, the shield lets accel2 pass.
    sim = sim_with(scene([(HALF + 56.0, 1, 22.1)], ego_speed=23.0))
    assert rule_verdict(sim, ACCEL2) == HEADWAY
    assert safe_set(sim)[ACCEL2]


def test_closing_fast_on_a_close_leader_leaves_only_the_hard_brake() -> None:
    # 8 m behind a car 10 m/s slower: no escape after any action but brake9.
    sim = sim_with(scene([(HALF + 8.0, 1, 15.0)]))
    assert safe_set(sim).tolist() == [False, False, True, False, False, False]
    executed, verdict = shield_actions(LookaheadShield("agent2"), np.array([ACCEL2]), sim, ROWS)
    assert (executed[0], verdict[0]) == (BRAKE9, 1)


@pytest.mark.parametrize("agent", ["agent1", "agent2"])
def test_a_pull_out_with_a_safe_abort_is_allowed_and_without_one_refused(agent: str) -> None:
    left = 1 if agent == "agent1" else LEFT
    lead = (HALF + 50.0, 0, 20.0)
    # Meeting in 10 s: no whole pass, which the rule layer demands, but time to abort.
    far = overtake_sim([lead, (400.0, 1, 20.0)], [1.0, -1.0])
    assert rule_verdict(far, left, agent) == ONCOMING
    assert safe_set(far, agent)[left]
    # Meeting in 2.5 s: the truck cannot get out and back in time.
    near = overtake_sim([lead, (100.0, 1, 20.0)], [1.0, -1.0])
    assert not safe_set(near, agent)[left]
    assert safe_set(near, agent)[0]


def test_mid_pass_with_the_passed_car_alongside_the_return_is_the_one_escape() -> None:
    # In the oncoming lane at 25 m/s, the passed car alongside the trailer, an oncoming car
    # 150 m ahead: the rule layer vetoes the return as a lane gap; it is the only escape.
    sim = overtake_sim([(-4.0, 0, 20.0), (150.0, 1, 20.0)], [1.0, -1.0], ego_lane=1, ego_speed=25)
    assert rule_verdict(sim, RIGHT) == LANE_GAP
    assert safe_set(sim).tolist() == [False, False, False, False, False, True]
    layer = SafetyLayer(Stubborn(KEEP), mode="on")
    assert not drive(sim, layer, 20)
    assert layer.interventions.counts["replaced"][0] >= 1
    # Without the shield the stubborn "keep" meets the oncoming car.
    again = overtake_sim([(-4.0, 0, 20.0), (150.0, 1, 20.0)], [1.0, -1.0], ego_lane=1, ego_speed=25)
    assert drive(again, Stubborn(KEEP), 20)


@pytest.mark.parametrize("passed_x", [-30.0, 0.0, 25.0])
def test_an_oncoming_car_that_speeds_up_forces_the_abort_or_the_pass(passed_x: float) -> None:
    # Mid-pass; the oncoming car, 350 m ahead at 20 m/s, wants 33 m/s. The agent would keep
    # its speed in the oncoming lane for good; the shield brings it back unharmed.
    def make():
        cars = [(passed_x, 0, 20.0), (350.0, 1, 20.0)]
        return overtake_sim(cars, [1.0, -1.0], 1, 22.0, desired=[20.0, 33.0])

    assert drive(make(), Stubborn(KEEP), 30)
    sim = make()
    assert not drive(sim, SafetyLayer(Stubborn(KEEP), mode="on"), 30)
    assert int(sim.ego[0, E_SET]) == 0


@pytest.mark.parametrize(
    ("car_speed", "desired"),
    [(16.0, 16.0), (29.85, 27.6)],
    ids=["same-speed", "passing-and-slowing"],
)
def test_a_change_into_a_car_alongside_is_unsafe_and_replaced(car_speed, desired) -> None:
    # At 16 m/s in lane 1, a car alongside in lane 2. Passing at 29.85 m/s, the car clears
    # the tractor's corner by centimetres at constant speed, and its own slight braking
    # (desired 27.6 m/s, about -0.26 m/s²) makes the cut-in a collision 0.8 s later.
    def make():
        return sim_with(scene([(-0.6, 2, car_speed)], ego_speed=16.0, desired=[desired]))

    real = make()
    for a in (LEFT, KEEP, KEEP):
        real.command(ROWS, np.array([a == LEFT]), np.zeros(1), np.zeros(1, bool))
        real.advance(ROWS)
    assert real.ego[0, E_COLL]
    assert not safe_set(make())[LEFT]
    sim = make()
    layer = SafetyLayer(Stubborn(LEFT), mode="on")
    assert layer.act(sim.observe(ROWS), sim, ROWS)[0] != LEFT
    assert layer.interventions.counts["replaced"][0] == 1
    assert not drive(sim, layer, 6)


def test_without_the_bottom_future_the_slowing_car_alongside_is_missed() -> None:
    # Why the third future exists: at constant speed or speeding up, the passing car clears.
    sim = sim_with(scene([(-0.6, 2, 29.85)], ego_speed=16.0, desired=[27.6]))
    two = LookaheadShield("agent2", SafetyParams(futures=("constant", "top")))
    assert two.check(sim, ROWS, np.array([[LEFT]]))[0][0, 0]
    bottom = LookaheadShield("agent2", SafetyParams(futures=("bottom",)))
    assert not bottom.check(sim, ROWS, np.array([[LEFT]]))[0][0, 0]


def test_the_bottom_future_slows_each_car_to_the_bottom_of_its_range() -> None:
    ranges = LookaheadShield.speed_ranges(sim_with(scene([])))  # slow, fast, oncoming
    assert ranges.tolist() == [[16.7, 23.6], [26.4, 33.3], [16.7, 23.6]]
    got = [bottom_speed(v, ranges) for v in (29.85, 24.0, 20.0, 10.0, 40.0)]
    # Only a fast car can be above 23.6 m/s; under 16.7 m/s a car may want its own speed.
    assert got == [26.4, 24.0, 16.7, 10.0, 26.4]


def test_with_q_values_the_highest_q_safe_action_is_executed() -> None:
    # Only brake9 is safe (8 m behind a car 10 m/s slower).
    sim = sim_with(scene([(HALF + 8.0, 1, 15.0)]))
    q = np.array([5.0, 4.0, 1.0, 6.0, 3.0, 2.0])
    layer = SafetyLayer(Stubborn(ACCEL2, q=q), mode="on")
    assert layer.act(sim.observe(ROWS), sim, ROWS)[0] == BRAKE9
    # A free road: every action but the off-road press is safe; the greedy one passes, even
    # where another has a higher Q.
    free = sim_with(scene([(HALF + 150.0, 1, 20.0)]))
    for greedy in (KEEP, BRAKE2, ACCEL2, RIGHT):
        layer = SafetyLayer(Stubborn(greedy, q=q), mode="on")
        assert layer.act(free.observe(ROWS), free, ROWS)[0] == greedy
    # Off the road to the left from the leftmost lane: the highest-Q safe one instead.
    top = sim_with(scene([], ego_lane=2))
    layer = SafetyLayer(Stubborn(LEFT, q=np.array([1.0, 2.0, 0.0, 3.0, 9.0, 0.5])), mode="on")
    assert layer.act(top.observe(ROWS), top, ROWS)[0] == ACCEL2


def test_without_q_values_the_stated_order_decides() -> None:
    top = sim_with(scene([], ego_lane=2))
    assert SafetyLayer(Stubborn(LEFT), mode="on").act(top.observe(ROWS), top, ROWS)[0] == KEEP
    assert SafetyLayer(Stubborn(1, "agent1"), mode="on").act(top.observe(ROWS), top, ROWS)[0] == 0


def test_no_safe_action_executes_the_longest_survivor_and_counts_it() -> None:
    # A stopped car 25 m ahead at 25 m/s: nothing escapes; brake9 survives longest.
    sim = sim_with(scene([(HALF + 25.0, 1, 0.0)]))
    layer = SafetyLayer(Stubborn(ACCEL2), mode="on")
    assert layer.act(sim.observe(ROWS), sim, ROWS)[0] == BRAKE9
    assert layer.interventions.counts["no_safe"][0] == 1


def test_the_shield_does_not_sense_beyond_its_range() -> None:
    # A stopped car 250 m ahead is out of the highway's 200 m range: a future without it.
    far = sim_with(scene([(HALF + 250.0, 1, 0.0)]))
    assert safe_set(far).all() == safe_set(sim_with(scene([]))).all()
    short = LookaheadShield("agent2", SafetyParams(sensor_range=5.0))
    close = sim_with(scene([(HALF + 8.0, 1, 15.0)]))
    assert short.check(close, ROWS, np.array([[ACCEL2]]))[0][0, 0]


def test_wrapper_in_shield_mode_reports_in_info_and_bad_modes_are_named() -> None:
    import gymnasium as gym

    import truck_lanes  # noqa: F401

    env = SafetyWrapper(gym.make("TruckHighway-v0", agent="agent2"), mode="on")
    env.reset(seed=0)
    env.unwrapped.sim.load(0, scene([], ego_lane=2))  # type: ignore[attr-defined]
    _, _, terminated, _, info = env.step(LEFT)
    assert not terminated
    assert info["safety"]["intervention"] == "replaced" and info["safety"]["action"] == KEEP
    assert info["safety"]["wanted"] == LEFT
    env.q_values = lambda obs: np.array([0.0, 0.0, 0.0, 1.0, 2.0, 0.0])
    env.unwrapped.sim.load(0, scene([], ego_lane=2))  # type: ignore[attr-defined]
    _, _, _, _, info = env.step(LEFT)
    assert info["safety"]["action"] == ACCEL2
    with pytest.raises(ValueError, match="safety='maybe' is not allowed"):
        SafetyLayer(Stubborn(KEEP), mode="maybe")
    with pytest.raises(ValueError, match=r"safety\.futures=\('slow',\) is not allowed"):
        SafetyParams(futures=("slow",))
    with pytest.raises(ValueError, match="a non-empty tuple of constant, top, bottom"):
        SafetyParams(futures=())
    with pytest.raises(ValueError, match=r"safety\.horizon_highway=0\.0 is out of range"):
        SafetyParams(horizon_highway=0.0)


def _survives(sim, first: int, brake: bool, steps: int) -> bool:
    """First action, then hold brake9 or the IDM-nearest action: a Python replay."""
    table = action_table("agent2")
    for t in range(steps):
        if t == 0:
            a = first
        else:
            rear, front, lo, hi = ego_extent(sim.veh, sim.ego, 0, sim.p)
            acc = ego_idm(sim.veh, sim.ego, 0, rear, front, lo, hi, sim.p)
            a = BRAKE9 if brake or acc < -2.0 else BRAKE2 if acc < 0.0 else KEEP
        sim.command(ROWS, table.lateral[[a]], table.accel[[a]], table.use_idm[[a]])
        sim.advance(ROWS)
        if sim.ego[0, E_COLL] or sim.ego[0, E_OFF]:
            return False
    return True


def _floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    # Without subnormals: torch, imported by other tests, flushes them to zero.
    return st.floats(lo, hi, allow_nan=False, allow_subnormal=False)


car = st.tuples(_floats(-120.0, 150.0), st.integers(0, 2), _floats(10.0, 33.0)).filter(
    lambda c: abs(c[0]) > HALF + 1.0 or c[1] != 1
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cars=st.lists(car, min_size=1, max_size=5), ego_speed=_floats(12.0, 25.0))
def test_every_action_called_safe_survives_every_future(cars, ego_speed: float) -> None:
    # Rebuilt independently: each future is a scene whose cars want one constant speed, and
    # the continuations are replayed in Python on the simulator's own kernels.
    shield = LookaheadShield("agent2")
    sim = sim_with(scene(cars, ego_speed=ego_speed))
    if sim.ego[0, E_COLL]:
        return
    safe = safe_set(sim)
    steps = shield.horizon_steps(sim)
    top = float(shield.future_speeds(sim)[1])
    ranges = shield.speed_ranges(sim)
    bottom = [bottom_speed(c[2], ranges) for c in cars]
    for action in np.flatnonzero(safe):
        ok = False
        for brake in (False, True):
            survived = True
            for desired in ([c[2] for c in cars], [top] * len(cars), bottom):
                future = sim_with(scene(cars, ego_speed=ego_speed, desired=desired))
                future.veh[0, 0, V_V] = ego_speed
                survived &= _survives(future, int(action), brake, steps)
            ok |= survived
        assert ok, f"action {action} called safe, but no continuation survives every future"


alongside = st.tuples(_floats(-HALF, HALF), st.sampled_from([0, 2]), _floats(10.0, 33.0))


def _apart(cars: list[tuple[float, int, float]]) -> bool:
    """A valid scene: no two cars of one lane closer than a car and a gap (10 m)."""
    return all(
        abs(a[0] - b[0]) > 10.0 for i, a in enumerate(cars) for b in cars[i + 1 :] if a[1] == b[1]
    )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    near=alongside,
    others=st.lists(car, max_size=3),
    ego_speed=_floats(12.0, 25.0),
    future=st.sampled_from(FUTURES),
)
# The cut-in that the constant and top futures missed: a car passing alongside that slows.
@example(near=(-0.6, 2, 29.85), others=[], ego_speed=16.0, future="bottom")
def test_every_action_called_safe_survives_the_real_state(near, others, ego_speed, future) -> None:
    # The shield senses speeds, not the cars' desired speeds. Here every car's true desired
    # speed is what one of its futures says (its guarantee; mixtures of futures are outside
    # it, docs/safety.md), a car is alongside, and each action called safe is rolled out from
    # a copy of the real state, not from the shield's own copies, by one of its continuations.
    cars = [near, *others]
    assume(_apart(cars))
    shield = LookaheadShield("agent2")
    probe = sim_with(scene(cars, ego_speed=ego_speed))
    if probe.ego[0, E_COLL]:
        return
    top = float(shield.future_speeds(probe)[1])
    ranges = shield.speed_ranges(probe)
    wanted = {
        "constant": lambda v: v,
        "top": lambda v: top,
        "bottom": lambda v: bottom_speed(v, ranges),
    }
    desired = [wanted[future](v) for _, _, v in cars]
    sim = sim_with(scene(cars, ego_speed=ego_speed, desired=desired))
    safe = safe_set(sim)
    steps = shield.horizon_steps(sim)
    for action in np.flatnonzero(safe):
        ok = any(_survives(copy.deepcopy(sim), int(action), b, steps) for b in (False, True))
        assert ok, f"action {action} called safe, but the real state collides after it"


def test_shielded_training_stores_the_executed_action_and_shields_with_the_learners_q() -> None:
    from truck_lanes.agents.config import RunConfig
    from truck_lanes.agents.training import _shield_with_q_values, make_env, make_model
    from truck_lanes.agents.vec_env import wrap_single_env

    cfg = RunConfig(safety="on")
    cfg.train.buffer_size = 100
    env = wrap_single_env(make_env(cfg))
    model = make_model(cfg, env, compile_update=False)
    _shield_with_q_values(env, model)
    wrapper = env.envs[0].env
    assert isinstance(wrapper, SafetyWrapper) and wrapper.q_values is not None
    obs = env.reset()
    assert wrapper.q_values(obs[0]).shape == (6,)
    model._last_obs = obs
    infos = [{"safety": {"action": KEEP, "intervention": "replaced", "counts": {}}}]
    model._store_transition(
        model.replay_buffer, np.array([LEFT]), obs, np.zeros(1), np.zeros(1, bool), infos
    )
    assert int(model.replay_buffer.actions[0].item()) == KEEP


@pytest.mark.parametrize("penalty", [None, -10.0])
def test_shielded_training_stores_a_refused_action_as_a_penalised_end_only_when_asked(
    penalty: float | None,
) -> None:
    from truck_lanes.agents.config import RunConfig
    from truck_lanes.agents.training import make_env, make_model
    from truck_lanes.agents.vec_env import wrap_single_env

    cfg = RunConfig(safety="on")
    cfg.train.buffer_size = 100
    cfg.train.shield_penalty = penalty
    env = wrap_single_env(make_env(cfg))
    model = make_model(cfg, env, compile_update=False)
    obs = env.reset()
    model._last_obs = obs
    buf = model.replay_buffer
    passed = [{"safety": {"action": LEFT, "intervention": "", "counts": {}}}]
    refused = [{"safety": {"action": KEEP, "intervention": "replaced", "counts": {}}}]
    reward = np.full(1, 0.5)
    model._store_transition(buf, np.array([LEFT]), obs, reward, np.zeros(1, bool), passed)
    model._store_transition(buf, np.array([LEFT]), obs, reward, np.zeros(1, bool), refused)
    stored = [
        (int(buf.actions[i].item()), float(buf.rewards[i].item()), bool(buf.dones[i].item()))
        for i in range(buf.pos)
    ]
    if penalty is None:
        assert stored == [(LEFT, 0.5, False), (KEEP, 0.5, False)]
    else:
        # The refused LEFT is stored once, as a terminal transition with the penalty, beside the
        # executed KEEP; an action that passed gets nothing extra.
        assert stored == [(LEFT, 0.5, False), (LEFT, penalty, True), (KEEP, 0.5, False)]
        assert np.array_equal(buf.observations[1], obs)


def test_a_positive_shield_penalty_is_refused_naming_the_field() -> None:
    from truck_lanes.agents.config import TrainConfig

    with pytest.raises(ParamError, match=r"train\.shield_penalty"):
        TrainConfig(shield_penalty=5.0)
