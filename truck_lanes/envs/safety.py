"""Safety layers under any policy: they replace unsafe decisions before they are executed.

The paper (Sect. V) notes that a learned policy is hard to certify and that a safety layer
commonly sits under it. Two layers exist, chosen by ``mode`` (docs/safety.md):

- ``"on"``, the **lookahead shield** (preemptive, Alshiekh et al., AAAI 2018): an action is
  safe when at least one continuation after it, within the agent's own action space, stays
  collision-free over a horizon (and, overtaking, ends back in the truck's own lane) in
  every future of a small set built from what the truck senses. A safe action passes
  unchanged; otherwise the policy's highest-Q safe action (without Q-values: the first safe
  action of :data:`SAFE_ORDER`) is executed; with none safe, the first action of the
  candidate that survives longest.
- ``"rules"``, the rule layer: one-decision checks of lane gaps, the pass time and the
  headway (:func:`safe_actions`).

:class:`SafetyLayer` wraps a policy of the evaluation harness; :class:`SafetyWrapper` puts
the same layer under a gymnasium env, for evaluation one episode at a time or for
shielded training. Both map actions to actions of the same space.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from truck_lanes.envs.actions import ACTION_NAMES, ActionTable, action_index, action_table
from truck_lanes.envs.policies import Policy
from truck_lanes.sim.core import BatchedSim
from truck_lanes.sim.layout import E_COLS, V_COLS
from truck_lanes.sim.lookahead import BRAKE, FOLLOW, PASS, build_futures, shield_rollout
from truck_lanes.sim.shield import (
    HEADWAY,
    Q_CHANGE_TIME,
    Q_COLS,
    Q_HEADWAY,
    Q_HORIZON,
    Q_MIN_GAP,
    Q_ONCOMING_LANE,
    Q_PASS_MARGIN,
    Q_RANGE,
    Q_REACTION,
    Q_RETURN_GAP,
    check_headway,
    check_lane_changes,
)
from truck_lanes.sim.validation import ParamError, check_range

MODES = ("off", "rules", "on")
"""``safety=`` values: no layer, the rule layer, the lookahead shield."""

INTERVENTIONS = ("off_road", "lane_gap", "oncoming", "headway")
"""Kinds of intervention of the rule layer, in the order of the verdict codes of
:mod:`truck_lanes.sim.shield`."""

SHIELD_INTERVENTIONS = ("replaced", "no_safe")
"""Kinds of intervention of the lookahead shield: an unsafe action replaced by a safe one
(verdict 1), and a decision with no safe action, which executes the candidate that survives
longest (verdict 2)."""

KINDS = {"rules": INTERVENTIONS, "on": SHIELD_INTERVENTIONS}

SAFE_ORDER = {"agent1": (0, 2, 1), "agent2": (0, 1, 3, 2, 5, 4)}
"""Without Q-values, an unsafe action becomes the first safe one of this order: Agent1
stay, right, left; Agent2 keep, brake2, accel2, brake9, right, left (the mildest change of
speed first, lane changes last)."""

FUTURES = ("constant", "top", "bottom")
"""Futures of the shield: every sensed car's desired speed held at its current speed,
raised to :attr:`SafetyParams.top_speed`, or lowered to the bottom of the training range
that its speed lies in (:func:`~truck_lanes.sim.lookahead.bottom_speed`)."""


@dataclass(frozen=True)
class SafetyParams:
    """Thresholds of the safety layer (docs/safety.md, "Rules")."""

    sensor_range: float | None = None
    """Vehicles whose centre is this far from the ego's centre are sensed; None = the
    observation's Δs_max, so the layer senses what the agent observes (200 m on the
    highway, 1,000 m when overtaking, 200 m for the 0.1 observation) [m]."""
    headway: float | None = None
    """Time headway T of the safe gap to a leader; None = the IDM's own T (1.6 s), so the
    safe gap is the desired gap that the IDM drivers and the reference keep [s]."""
    min_gap: float = 2.0
    """Least bumper gap to the new leader during a lane change: the IDM's jam distance d0,
    the gap that IDM traffic keeps at standstill [m]."""
    reaction_time: float = 1.0
    """Constant-speed time before the ego brakes after a lane change: one decision
    interval, since Agent2's lane change holds the speed that long [s]."""
    change_time: float = 3.0
    """Duration of the change back in a pass: the slowest one-lane change of the lateral
    controller (about 3 s at 15 m/s, docs/simulator.md) [s]."""
    pass_margin: float = 3.0
    """A pass must end this long before the first oncoming car would meet the ego. It
    covers oncoming cars that speed up along their trajectories (up to 23.6 m/s, at most
    0.7 m/s² of IDM acceleration) [s]."""
    return_gap: float = 5.0
    """The pass ends when the ego's rear bumper is this far ahead of the passed car's front
    bumper: just over the 4.8 m near-collision distance [m]."""
    pass_horizon: float = 60.0
    """A pass that does not end within this time is unsafe [s]."""
    horizon_highway: float = 6.0
    """Shield: length of each lookahead on the highway. Covers a hard brake from 25 m/s to
    a stopped leader (under 3 s) and a lane change (about 3 s); tuned on seeds apart from
    the evaluation's (docs/safety.md, "Tuning") [s]."""
    horizon_overtake: float = 12.0
    """Shield: length of each lookahead of Agent2 when overtaking. Covers an abort from the
    oncoming lane (brake, let the passed car by, change back: under 10 s) with the oncoming
    car's approach; tuned on seeds apart from the evaluation's [s]."""
    horizon_overtake_agent1: float = 24.0
    """Shield: the same for Agent1, which cannot brake below the IDM and passes at the
    IDM's acceleration: its pass of a slow car takes over 20 s, and a lookahead that ends
    before the pass does refuses it (12 s: p̃ 1.048 against 1.092 unshielded on the tuning
    seeds) [s]."""
    futures: tuple[str, ...] = FUTURES
    """Shield: the futures every safe action must survive, from :data:`FUTURES`: the sensed
    cars at constant speed (what they do now), all of them speeding up to ``top_speed``
    (oncoming cars close sooner, followers close up), and all of them slowing down to the
    bottom of their training range (leaders close in, a car passing alongside stays there
    longer: without it, a cut-in that misses a passing car by centimetres at constant
    speed passed, and the car's own slight braking made it a collision) [-]."""
    top_speed: float | None = None
    """Shield: desired speed of every sensed car in the ``top`` future; None = the top of the
    training ranges, max(traffic.slow_range[1], traffic.fast_range[1]) (33.3 m/s) [m/s]."""
    pass_clear_ahead: float = 20.0
    """Shield: a pass continuation changes back once no car in the lane to its right is
    this close ahead of the truck's front bumper (and the gaps admit it) [m]."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "futures":
                bad = [v for v in value if v not in FUTURES]
                if bad or not value:
                    raise ParamError(
                        f"safety.futures={value!r} is not allowed: a non-empty tuple of "
                        f"{', '.join(FUTURES)}"
                    )
                continue
            check_range(value is None or value >= 0, f"safety.{f.name}", ">= 0", value)
        for name in ("horizon_highway", "horizon_overtake", "horizon_overtake_agent1"):
            check_range(getattr(self, name) > 0, f"safety.{name}", "> 0", getattr(self, name))

    def pack(self, sim: BatchedSim) -> np.ndarray:
        """The thresholds as the float64 vector that the compiled checks read."""
        params = sim.params
        q = np.zeros(Q_COLS)
        q[Q_RANGE] = self.sensor_range if self.sensor_range is not None else params.obs_range
        q[Q_HEADWAY] = self.headway if self.headway is not None else params.idm.T
        q[Q_MIN_GAP], q[Q_REACTION] = self.min_gap, self.reaction_time
        q[Q_CHANGE_TIME], q[Q_PASS_MARGIN] = self.change_time, self.pass_margin
        q[Q_RETURN_GAP], q[Q_HORIZON] = self.return_gap, self.pass_horizon
        sc = params.scenario
        q[Q_ONCOMING_LANE] = sc.n_lanes - 1 if sc.kind == "overtake" else -1
        return q


def safe_actions(
    agent: str, actions: np.ndarray, sim: BatchedSim, rows: np.ndarray, params: SafetyParams
) -> tuple[np.ndarray, np.ndarray]:
    """The actions that the layer lets through, and the verdict code per row (0 = none).

    Args:
        agent: ``"agent1"`` or ``"agent2"``: the action space of ``actions``.
        actions: the policy's actions for ``rows`` of ``sim``.
        sim: the simulator that will execute them.
        rows: the rows of ``sim`` that ``actions`` belong to.
        params: the layer's thresholds.
    """
    table = action_table(agent)
    actions = np.asarray(actions, dtype=np.int64).copy()
    q = params.pack(sim)
    verdict = np.zeros(len(rows), dtype=np.int64)
    check_lane_changes(sim.veh, sim.ego, rows, table.lateral[actions], sim.p, q, verdict)
    # Action 0 is "stay" (Agent1) or "keep" (Agent2): in lane, speed as before.
    actions[verdict != 0] = 0
    if agent == "agent2":
        headway = np.zeros(len(rows), dtype=np.int64)
        idm_acc = np.zeros(len(rows))
        check_headway(
            sim.veh, sim.ego, rows, table.lateral[actions], table.accel[actions], sim.p, q,
            headway, idm_acc,
        )  # fmt: skip
        hit = headway != 0
        if hit.any():
            actions[hit] = _braking_action(table, idm_acc[hit])
            verdict[hit & (verdict == 0)] = HEADWAY
    return actions, verdict


def idm_fallback_actions(
    agent: str, sim: BatchedSim, rows: np.ndarray, params: SafetyParams | None = None
) -> np.ndarray:
    """Stay in the lane at the IDM's speed: the fallback action per row of ``rows``.

    Agent1: action 0 ("stay", whose speed is the IDM's). Agent2: an in-lane action chosen
    from the IDM's acceleration towards the leaders in the ego's lane(s), as the safety layer
    computes it (:func:`~truck_lanes.sim.shield.check_headway`): when the IDM brakes, the
    mildest braking action at least as strong (the layer's own rule); otherwise the in-lane
    action nearest its acceleration ("keep" below 1 m/s², "accel2" from there).

    Args:
        agent: ``"agent1"`` or ``"agent2"``.
        sim: the simulator whose rows are to act.
        rows: the rows of ``sim``.
        params: the thresholds that decide which leaders are sensed; default SafetyParams.
    """
    rows = np.asarray(rows, dtype=np.int64)
    if agent == "agent1":
        return np.zeros(len(rows), dtype=np.int64)
    table = action_table(agent)
    q = (params or SafetyParams()).pack(sim)
    idm_acc = np.zeros(len(rows))
    stay = np.zeros(len(rows), dtype=np.int64)
    check_headway(
        sim.veh, sim.ego, rows, table.lateral[stay], table.accel[stay], sim.p, q,
        np.zeros(len(rows), dtype=np.int64), idm_acc,
    )  # fmt: skip
    in_lane = np.flatnonzero((table.lateral == 0) & (table.accel >= 0.0))
    nearest = in_lane[np.abs(table.accel[in_lane][None, :] - idm_acc[:, None]).argmin(axis=1)]
    braking = idm_acc < 0.0
    out = nearest.astype(np.int64)
    if braking.any():
        out[braking] = _braking_action(table, idm_acc[braking])
    return out


def _braking_action(table: ActionTable, wanted: np.ndarray) -> np.ndarray:
    """Per wanted acceleration, the in-lane action that brakes at least that hard."""
    in_lane = np.flatnonzero((table.lateral == 0) & (table.accel < 0.0))
    braking = in_lane[np.argsort(-table.accel[in_lane])]  # mildest first
    out = np.full(len(wanted), braking[-1], dtype=np.int64)
    for i in braking[::-1]:
        out[table.accel[i] <= wanted] = i
    return out


class LookaheadShield:
    """The lookahead shield's verdicts: which candidate actions leave an escape.

    For each row and candidate first action, every continuation of :meth:`continuations`
    is rolled out in every future of ``params.futures``, all as one batch of
    :func:`~truck_lanes.sim.lookahead.shield_rollout`. The futures see only the cars within
    the sensor range, at their sensed positions and speeds (docs/safety.md, "Futures").

    Args:
        agent: the action space of the candidates.
        params: horizons, futures and sensor range; default :class:`SafetyParams`.
    """

    def __init__(self, agent: str, params: SafetyParams | None = None) -> None:
        self.table = action_table(agent)
        self.agent = agent
        self.params = params or SafetyParams()
        self.rollouts = 0
        """Candidate rollouts simulated so far (rows × actions × continuations × futures)."""

    def continuations(self, sim: BatchedSim) -> tuple[int, ...]:
        """The continuations (:mod:`truck_lanes.sim.lookahead` codes) tried after each action."""
        overtake = sim.params.scenario.kind == "overtake"
        if self.agent == "agent1":
            return (FOLLOW, PASS) if overtake else (FOLLOW,)
        return (FOLLOW, BRAKE, PASS) if overtake else (FOLLOW, BRAKE)

    def future_speeds(self, sim: BatchedSim) -> np.ndarray:
        """Each future's desired speed for every sensed car [m/s].

        NaN = its current speed; -1 = the bottom of its range (:meth:`speed_ranges`).
        """
        tr = sim.params.traffic
        top = self.params.top_speed
        top = max(tr.slow_range[1], tr.fast_range[1]) if top is None else top
        code = {"constant": np.nan, "top": top, "bottom": -1.0}
        return np.array([code[f] for f in self.params.futures])

    @staticmethod
    def speed_ranges(sim: BatchedSim) -> np.ndarray:
        """The training ranges of the cars' desired speeds, ``(3, 2)`` (low, high) [m/s]."""
        tr = sim.params.traffic
        return np.array([tr.slow_range, tr.fast_range, tr.oncoming_range], dtype=float)

    def horizon_steps(self, sim: BatchedSim) -> int:
        """Decisions per lookahead."""
        pr = self.params
        if sim.params.scenario.kind != "overtake":
            h = pr.horizon_highway
        else:
            h = pr.horizon_overtake_agent1 if self.agent == "agent1" else pr.horizon_overtake
        return max(1, round(h / sim.params.decision_interval))

    def check(
        self, sim: BatchedSim, rows: np.ndarray, candidates: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Roll out ``candidates`` ``(len(rows), K)`` (actions) of ``rows``.

        Returns:
            ``safe`` ``(len(rows), K)``: some continuation survives (and, overtaking, ends out
            of the oncoming lane) in every future; ``survival`` ``(len(rows), K)``: the longest
            time survived over the continuations, each in its worst future [s].
        """
        conts = np.array(self.continuations(sim), dtype=np.int64)
        speeds_f = self.future_speeds(sim)
        n, k_n = candidates.shape
        c_n, f_n = len(conts), len(speeds_f)
        reps = k_n * c_n
        m_n = n * reps * f_n
        sc = sim.params.scenario
        pr = self.params
        q = np.zeros(Q_COLS)
        # Only sensed cars are in the copies: the return checks need no range of their own.
        q[Q_RANGE], q[Q_MIN_GAP], q[Q_REACTION] = 1e9, pr.min_gap, pr.reaction_time
        oncoming = sc.n_lanes - 1 if sc.kind == "overtake" else -1
        q[Q_ONCOMING_LANE] = oncoming
        sensor = pr.sensor_range if pr.sensor_range is not None else sim.params.obs_range
        veh = np.empty((m_n, sim.n_slots, V_COLS))
        ego = np.empty((m_n, E_COLS))
        starts = np.zeros((m_n, sim.n_slots, 1))
        speeds = np.zeros((m_n, sim.n_slots, 1))
        build_futures(
            sim.veh, sim.ego, np.asarray(rows, dtype=np.int64), sim.p, sensor, speeds_f,
            self.speed_ranges(sim), reps, veh, ego, speeds,
        )  # fmt: skip
        # Copy m = ((r * K + k) * C + c) * F + f.
        first = np.repeat(candidates.reshape(-1), c_n * f_n)
        cont = np.tile(np.repeat(conts, f_n), n * k_n)
        survived = np.zeros(m_n)
        ok = np.zeros(m_n, dtype=np.bool_)
        shield_rollout(
            veh, ego, starts, speeds, sim.p, q,
            self.table.lateral[first].astype(np.int64), self.table.accel[first].astype(float),
            self.table.use_idm[first].astype(np.bool_), cont, np.full(m_n, -1, dtype=np.int64),
            False, self.agent == "agent2",
            oncoming, pr.pass_clear_ahead, self.horizon_steps(sim), survived, ok,
        )  # fmt: skip
        self.rollouts += m_n
        ok4: np.ndarray = ok.reshape(n, k_n, c_n, f_n)
        safe: np.ndarray = np.all(ok4, axis=3).any(axis=2)
        survival: np.ndarray = survived.reshape(n, k_n, c_n, f_n).min(axis=3).max(axis=2)
        return safe, survival


def shield_actions(
    shield: LookaheadShield,
    actions: np.ndarray,
    sim: BatchedSim,
    rows: np.ndarray,
    q_values: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The actions the shield executes, and the verdict per row (0 none, 1 replaced, 2 none safe).

    Each row's own action is checked first; only the rows where it is unsafe have all their
    actions rolled out.

    Args:
        shield: the shield.
        actions: the policy's actions for ``rows``.
        sim: the simulator that will execute them.
        rows: the rows of ``sim`` that ``actions`` belong to.
        q_values: for the unsafe rows' indices into ``rows``, the policy's Q-values
            ``(len(idx), n_actions)``; None = choose by :data:`SAFE_ORDER`.
    """
    actions = np.asarray(actions, dtype=np.int64).copy()
    verdict = np.zeros(len(rows), dtype=np.int64)
    if len(rows) == 0:
        return actions, verdict
    safe, _ = shield.check(sim, rows, actions[:, None])
    bad = np.flatnonzero(~safe[:, 0])
    if bad.size == 0:
        return actions, verdict
    n_actions = len(ACTION_NAMES[shield.agent])
    every = np.broadcast_to(np.arange(n_actions), (bad.size, n_actions))
    safe_all, survival = shield.check(sim, rows[bad], np.ascontiguousarray(every))
    if q_values is not None:
        pref = np.asarray(q_values(bad), dtype=float)
    else:
        # Earlier in the stated order = preferred.
        rank = np.empty(n_actions)
        rank[list(SAFE_ORDER[shield.agent])] = -np.arange(n_actions)
        pref = np.broadcast_to(rank, (bad.size, n_actions))
    any_safe: np.ndarray = np.any(safe_all, axis=1)
    # Among safe actions the preference decides; with none, the longest survival, then it.
    order = np.argsort(-pref, axis=1, kind="stable")
    key = np.where(any_safe[:, None], safe_all, survival == survival.max(axis=1, keepdims=True))
    ranked = np.take_along_axis(key, order, axis=1)
    actions[bad] = order[np.arange(bad.size), np.argmax(ranked, axis=1)]
    verdict[bad] = np.where(any_safe, 1, 2)
    return actions, verdict


class InterventionCounter:
    """Interventions per kind and per simulator row, since the last :meth:`reset`.

    Args:
        kinds: the kinds, in the order of their verdict codes (1, 2, ...).
    """

    def __init__(self, kinds: tuple[str, ...] = INTERVENTIONS) -> None:
        self.kinds = kinds
        self.counts: dict[str, np.ndarray] = {}
        self.decisions = 0

    def reset(self, n_rows: int) -> None:
        """Zero the counts of ``n_rows`` rows."""
        self.counts = {k: np.zeros(n_rows, dtype=np.int64) for k in self.kinds}
        self.decisions = 0

    def add(self, rows: np.ndarray, verdict: np.ndarray) -> None:
        """Count one decision of ``rows`` with verdict codes ``verdict``."""
        self.decisions += len(rows)
        for code, kind in enumerate(self.kinds, start=1):
            np.add.at(self.counts[kind], rows[verdict == code], 1)

    def per_episode(self) -> dict[str, float]:
        """Mean interventions per row (one episode per row in the harness), by kind."""
        return {k: float(np.mean(c)) if c.size else 0.0 for k, c in self.counts.items()}


def intervention_kinds(mode: str, verdict: np.ndarray) -> tuple[str, ...]:
    """The kind of intervention of each verdict code of ``mode`` (``""`` where it passed)."""
    kinds = ("", *KINDS[mode])
    return tuple(kinds[int(v)] for v in verdict)


def _check_mode(mode: str) -> None:
    if mode not in ("rules", "on"):
        raise ParamError(f"safety={mode!r} is not allowed for a layer: choose one of rules, on")


class SafetyLayer:
    """Wraps a :class:`~truck_lanes.envs.policies.Policy` of the harness with a layer.

    A policy with a ``q_values(obs)`` method (``(B, n_actions)``, as
    :class:`~truck_lanes.agents.policy.SB3Policy`) gets its highest-Q safe action from the
    shield; any other policy the first safe one of :data:`SAFE_ORDER`.

    Args:
        policy: the policy whose decisions are checked.
        params: the thresholds; default :class:`SafetyParams`.
        mode: ``"on"`` (the lookahead shield) or ``"rules"`` (the rule layer).

    Attributes:
        interventions: counts by kind and simulator row; reset whenever a new simulator
            (a new batch of episodes) is seen.
        last_wanted: the wrapped policy's actions of the last :meth:`act`.
        last_kinds: the kind of intervention of each row of the last :meth:`act` (a kind
            of ``KINDS[mode]``, or ``""`` where the action passed), as the ``intervention``
            of :class:`SafetyWrapper`'s ``info["safety"]``.
    """

    def __init__(
        self, policy: Policy, params: SafetyParams | None = None, mode: str = "on"
    ) -> None:
        _check_mode(mode)
        self.policy = policy
        self.params = params or SafetyParams()
        self.mode = mode
        self.name = f"{policy.name}+{'shield' if mode == 'on' else 'rules'}"
        self.agent = policy.agent
        self.interventions = InterventionCounter(KINDS[mode])
        self.shield = LookaheadShield(self.agent, self.params)
        self._sim: BatchedSim | None = None
        self.last_wanted = np.zeros(0, dtype=np.int64)
        self.last_kinds: tuple[str, ...] = ()

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """The wrapped policy's actions, with the unsafe ones replaced."""
        if sim is not self._sim:
            self._sim = sim
            self.interventions.reset(sim.batch_size)
        actions = self.policy.act(obs, sim, rows)
        self.last_wanted = np.asarray(actions)
        if self.mode == "rules":
            safe, verdict = safe_actions(self.agent, actions, sim, rows, self.params)
        else:
            q_fn = getattr(self.policy, "q_values", None)
            q = None if q_fn is None else (lambda idx: q_fn(obs[idx]))
            safe, verdict = shield_actions(self.shield, actions, sim, rows, q)
        self.interventions.add(rows, verdict)
        self.last_kinds = intervention_kinds(self.mode, verdict)
        return safe


class SafetyWrapper(gym.Wrapper[np.ndarray, np.int64, np.ndarray, np.int64]):
    """A layer under a Truck* env: each action is checked before it is executed.

    ``info["safety"]`` after each step holds ``wanted`` (the action asked for), ``action``
    (the executed action),
    ``intervention`` (a kind of the mode's kinds, :data:`KINDS`, or ``""``) and ``counts``
    (this episode's interventions by kind). The learner's replay stores the executed action
    (:class:`~truck_lanes.agents.dqn.DoubleDQN` reads ``info["safety"]["action"]``), so each
    stored transition is one the env really made.

    Args:
        env: a ``TruckHighway-v0`` / ``TruckOvertake-v0`` env (wrapped or not).
        params: the thresholds; default :class:`SafetyParams`.
        mode: ``"on"`` (the lookahead shield) or ``"rules"`` (the rule layer).

    Attributes:
        q_values: optional callable from one observation to its Q-values ``(n_actions,)``:
            with it the shield executes the highest-Q safe action (training sets it to the
            learner's online network); without, the first safe one of :data:`SAFE_ORDER`.
    """

    def __init__(
        self,
        env: gym.Env[np.ndarray, np.int64],
        params: SafetyParams | None = None,
        mode: str = "on",
    ):
        super().__init__(env)
        _check_mode(mode)
        base = env.unwrapped
        if not isinstance(getattr(base, "sim", None), BatchedSim):
            raise ValueError(
                "SafetyWrapper needs a truck_lanes env (TruckHighway-v0 or TruckOvertake-v0)"
            )
        self.params = params or SafetyParams()
        self.mode = mode
        self.kinds = KINDS[mode]
        self.agent: str = base.agent  # type: ignore[attr-defined]
        self.shield = LookaheadShield(self.agent, self.params)
        self.q_values: Callable[[np.ndarray], np.ndarray] | None = None
        self._rows = np.zeros(1, dtype=np.int64)
        self._counts = dict.fromkeys(self.kinds, 0)
        self._obs: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the env and this episode's counts."""
        self._counts = dict.fromkeys(self.kinds, 0)
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(
        self, action: np.int64 | int
    ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Check ``action``, then step the env with the action the layer lets through."""
        n = len(ACTION_NAMES[self.agent])
        if not 0 <= action_index(action) < n:
            # Let the env raise its own error, naming the allowed actions.
            return self.env.step(action)  # type: ignore[arg-type]
        sim = self.env.unwrapped.sim  # type: ignore[attr-defined]
        wanted = np.array([int(action)])
        if self.mode == "rules":
            safe, verdict = safe_actions(self.agent, wanted, sim, self._rows, self.params)
        else:
            q_fn, obs = self.q_values, self._obs
            q = None
            if q_fn is not None and obs is not None:
                q = lambda idx: np.asarray(q_fn(obs))[None, :]  # noqa: E731
            safe, verdict = shield_actions(self.shield, wanted, sim, self._rows, q)
        kind = intervention_kinds(self.mode, verdict)[0]
        if kind:
            self._counts[kind] += 1
        obs_next, reward, terminated, truncated, info = self.env.step(safe[0])
        self._obs = obs_next
        info["safety"] = {
            "wanted": int(wanted[0]),
            "action": int(safe[0]),
            "intervention": kind,
            "counts": dict(self._counts),
        }
        return obs_next, reward, terminated, truncated, info
