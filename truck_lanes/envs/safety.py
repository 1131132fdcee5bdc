"""A safety layer under any policy: it vetoes unsafe decisions before they are executed.

The paper (Sect. V) notes that a learned policy is hard to certify and that a safety layer
commonly sits under it. :class:`SafetyLayer` wraps a policy of the evaluation harness;
:class:`SafetyWrapper` puts the same layer under a gymnasium env, for evaluation one episode
at a time or for "shielded" training. docs/safety.md gives the rules and their reasons.

The layer maps actions to actions of the same space, so that the harness, the env and the
replay buffer see nothing but ordinary actions:

- a lane change off the road, into unsafe gaps, or into the oncoming lane without time for
  the whole pass becomes action 0 (Agent1 "stay", Agent2 "keep": in lane, at constant
  speed, which is what a lane-change action of Agent2 does longitudinally);
- for Agent2, an acceleration that would bring the truck inside the safe gap to a leader
  becomes the mildest braking action at least as strong as the IDM's choice.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from truck_lanes.envs.actions import ACTION_NAMES, ActionTable, action_index, action_table
from truck_lanes.envs.policies import Policy
from truck_lanes.sim.core import BatchedSim
from truck_lanes.sim.shield import (
    HEADWAY,
    LANE_GAP,
    OFF_ROAD,
    ONCOMING,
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
from truck_lanes.sim.validation import check_range

INTERVENTIONS = ("off_road", "lane_gap", "oncoming", "headway")
"""Kinds of intervention, in the order of the verdict codes of :mod:`truck_lanes.sim.shield`."""

_KIND_CODE = {"off_road": OFF_ROAD, "lane_gap": LANE_GAP, "oncoming": ONCOMING, "headway": HEADWAY}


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

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            check_range(value is None or value >= 0, f"safety.{f.name}", ">= 0", value)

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


class InterventionCounter:
    """Interventions per kind and per simulator row, since the last :meth:`reset`."""

    def __init__(self) -> None:
        self.counts: dict[str, np.ndarray] = {}
        self.decisions = 0

    def reset(self, n_rows: int) -> None:
        """Zero the counts of ``n_rows`` rows."""
        self.counts = {k: np.zeros(n_rows, dtype=np.int64) for k in INTERVENTIONS}
        self.decisions = 0

    def add(self, rows: np.ndarray, verdict: np.ndarray) -> None:
        """Count one decision of ``rows`` with verdict codes ``verdict``."""
        self.decisions += len(rows)
        for kind, code in _KIND_CODE.items():
            np.add.at(self.counts[kind], rows[verdict == code], 1)

    def per_episode(self) -> dict[str, float]:
        """Mean interventions per row (one episode per row in the harness), by kind."""
        return {k: float(np.mean(c)) if c.size else 0.0 for k, c in self.counts.items()}


class SafetyLayer:
    """Wraps a :class:`~truck_lanes.envs.policies.Policy` of the harness with the layer.

    Args:
        policy: the policy whose decisions are checked.
        params: the thresholds; default :class:`SafetyParams`.

    Attributes:
        interventions: counts by kind and simulator row; reset whenever a new simulator
            (a new batch of episodes) is seen.
    """

    def __init__(self, policy: Policy, params: SafetyParams | None = None) -> None:
        self.policy = policy
        self.params = params or SafetyParams()
        self.name = f"{policy.name}+safety"
        self.agent = policy.agent
        self.interventions = InterventionCounter()
        self._sim: BatchedSim | None = None

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """The wrapped policy's actions, with the unsafe ones replaced."""
        if sim is not self._sim:
            self._sim = sim
            self.interventions.reset(sim.batch_size)
        actions = self.policy.act(obs, sim, rows)
        safe, verdict = safe_actions(self.agent, actions, sim, rows, self.params)
        self.interventions.add(rows, verdict)
        return safe


class SafetyWrapper(gym.Wrapper[np.ndarray, np.int64, np.ndarray, np.int64]):
    """The safety layer under a Truck* env: each action is checked before it is executed.

    ``info["safety"]`` after each step holds ``action`` (the executed action),
    ``intervention`` (a kind of :data:`INTERVENTIONS`, or ``""``) and ``counts`` (this
    episode's interventions by kind). The reward, the replay buffer and the learner see the
    agent's own action and the outcome of the executed one: a shield after the policy, as in
    shielded learning (Alshiekh et al., AAAI 2018).

    Args:
        env: a ``TruckHighway-v0`` / ``TruckOvertake-v0`` env (wrapped or not).
        params: the thresholds; default :class:`SafetyParams`.
    """

    def __init__(self, env: gym.Env[np.ndarray, np.int64], params: SafetyParams | None = None):
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(getattr(base, "sim", None), BatchedSim):
            raise ValueError("SafetyWrapper needs a truck_lanes env (TruckHighway-v0 or -v0)")
        self.params = params or SafetyParams()
        self.agent: str = base.agent  # type: ignore[attr-defined]
        self._rows = np.zeros(1, dtype=np.int64)
        self._counts = dict.fromkeys(INTERVENTIONS, 0)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the env and this episode's counts."""
        self._counts = dict.fromkeys(INTERVENTIONS, 0)
        return self.env.reset(seed=seed, options=options)

    def step(
        self, action: np.int64 | int
    ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Check ``action``, then step the env with the action the layer lets through."""
        n = len(ACTION_NAMES[self.agent])
        if not 0 <= action_index(action) < n:
            # Let the env raise its own error, naming the allowed actions.
            return self.env.step(action)  # type: ignore[arg-type]
        sim = self.env.unwrapped.sim  # type: ignore[attr-defined]
        safe, verdict = safe_actions(
            self.agent, np.array([int(action)]), sim, self._rows, self.params
        )
        kind = INTERVENTIONS[int(verdict[0]) - 1] if verdict[0] else ""
        if kind:
            self._counts[kind] += 1
        obs, reward, terminated, truncated, info = self.env.step(safe[0])
        info["safety"] = {
            "action": int(safe[0]),
            "intervention": kind,
            "counts": dict(self._counts),
        }
        return obs, reward, terminated, truncated, info
