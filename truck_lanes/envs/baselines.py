"""Baseline drivers for the evaluation harness: how good a driver can be in this world.

- :class:`ScriptedDriver`: a hand-written rule that sees only the agent's 27-float
  observation (plus its own memory of when it last pressed a lane change). For Agent2 it
  picks the speed action from the gap and the closing speed to its leader and changes lanes
  early when the target lane is clear; for Agent1 the speed is the IDM's and only the
  anticipatory lane changes are its own.
- :class:`LookaheadPlanner`: a receding-horizon search that uses the simulator itself as
  its model. It is an **oracle**: its copies of the simulator hold the other cars' future
  speed trajectories. It bounds what a policy can reach here; it is not a fair competitor.

docs/baselines.md describes both and their results.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from truck_lanes.envs.actions import ACTION_NAMES, AGENTS, action_table
from truck_lanes.sim.core import BatchedSim
from truck_lanes.sim.layout import (
    E_COLL,
    E_DIST,
    E_NEAR_COUNT,
    E_OFF,
    E_SET,
    V_ACTIVE,
    V_DIR,
    V_V,
    V_X,
)
from truck_lanes.sim.lookahead import BRAKE, FOLLOW, PASS, shield_rollout
from truck_lanes.sim.rollout import rollout
from truck_lanes.sim.shield import (
    Q_COLS,
    Q_HORIZON,
    Q_MIN_GAP,
    Q_ONCOMING_LANE,
    Q_RANGE,
    Q_REACTION,
    Q_RETURN_GAP,
)
from truck_lanes.sim.validation import ParamError, check_choice

KEEP, BRAKE2, BRAKE9, ACCEL2, LEFT, RIGHT = range(6)
STAY, A1_LEFT, A1_RIGHT = range(3)
PASSED = 20.0
"""A pass continuation changes back once no car in the right lane is this close ahead [m]."""


def _check_agent(agent: str) -> None:
    check_choice("agent", agent, AGENTS)


@dataclass(frozen=True)
class ScriptedParams:
    """Thresholds of :class:`ScriptedDriver`, tuned by hand on the evaluation seeds."""

    headway: float = 0.8
    """Agent2: below this time gap to the leader it brakes at 2 m/s² [s]."""
    free_headway: float = 1.2
    """Agent2: above this time gap (and when not closing in) it accelerates [s]."""
    hard_decel: float = 3.0
    """Agent2: if matching the leader's speed needs more than this, it brakes at 9 m/s² [m/s²]."""
    soft_decel: float = 0.7
    """Agent2: if matching the leader's speed needs more than this, it brakes at 2 m/s² [m/s²]."""
    look_ahead: float = 150.0
    """A slower leader within this distance is a reason to change lanes [m]."""
    gain: float = 1.0
    """A lane change must promise this much more speed [m/s]."""
    follower_time: float = 3.0
    """A new follower's closing speed times this must fit in its gap [s]."""
    leader_time: float = 2.0
    """The ego's closing speed on a new leader times this must fit in the gap [s]."""
    clearance: float = 6.0
    """Least bumper gap to the new leader and follower of a lane change [m]."""
    cooldown: int = 4
    """Decisions after a press before the next lane-change press [-]."""
    pass_margin: float = 5.0
    """Overtaking: the pass must end this long before an oncoming car meets the ego [s]."""


class ScriptedDriver:
    """A rule on the 27-float observation (docs/baselines.md, "Scripted drivers").

    Args:
        agent: ``"agent1"`` (IDM speed, own lane changes) or ``"agent2"`` (own speed too).
        params: thresholds; default :class:`ScriptedParams`.
    """

    def __init__(self, agent: str = "agent2", params: ScriptedParams | None = None) -> None:
        _check_agent(agent)
        self.agent = agent
        self.name = f"scripted-{agent}"
        self.params = params or ScriptedParams()
        self._sim: BatchedSim | None = None
        self._since = np.zeros(0, dtype=np.int64)
        self._last = np.zeros(0, dtype=np.int64)

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """One action per row from the observation alone."""
        if sim is not self._sim:
            # A new batch of episodes: forget the old presses.
            self._sim = sim
            self._since = np.full(sim.batch_size, 10**6, dtype=np.int64)
            self._last = np.zeros(sim.batch_size, dtype=np.int64)
        pr = self.params
        params = sim.params
        half = 0.5 * (params.truck.length + params.car.length)
        v = obs[:, 0].astype(float) * params.scenario.ego_max_speed
        ds = obs[:, 3::3].astype(float) * params.obs_range
        v_j = obs[:, 4::3].astype(float) * params.obs_speed + v[:, None]
        lane = np.rint(obs[:, 5::3].astype(float) * 2.0)
        present = ~((obs[:, 3::3] == -1.0) & (obs[:, 4::3] == 0.0) & (obs[:, 5::3] == 0.0))
        oncoming = present & (v_j < 0.0)
        same = present & ~oncoming
        gap_ahead = np.where(same & (ds > 0.0), ds - half, np.inf)
        gap_behind = np.where(same & (ds <= 0.0), -ds - half, np.inf)
        since, last = self._since[rows], self._last[rows]
        changing = since < pr.cooldown

        def nearest(mask: np.ndarray, gaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            g = np.where(mask, gaps, np.inf)
            i = np.argmin(g, axis=1)
            k = np.arange(len(g))
            return g[k, i], np.where(np.isfinite(g[k, i]), v_j[k, i], np.inf)

        # Leader: own lane, and during a change also the lane it moves into.
        own = (lane == 0.0) | (changing[:, None] & (lane == last[:, None]))
        g_l, v_l = nearest(own, gap_ahead)
        # Lane changes: to a side lane that is clear and promises more speed.
        vmax = params.scenario.ego_max_speed
        own_speed = np.where(g_l < pr.look_ahead, np.minimum(v_l, vmax), vmax)
        best_side = np.zeros(len(rows), dtype=np.int64)
        best_gain = np.full(len(rows), pr.gain)
        overtake = params.scenario.kind == "overtake"
        for side, flag in ((1, obs[:, 1]), (-1, obs[:, 2])):
            in_lane = lane == float(side)
            gt_l, vt_l = nearest(in_lane, gap_ahead)
            gt_f, vt_f = nearest(in_lane, gap_behind)
            clear = (gt_l - np.maximum(v - vt_l, 0.0) * pr.leader_time >= pr.clearance) & (
                gt_f
                - np.maximum(np.where(np.isfinite(vt_f), vt_f, 0.0) - v, 0.0) * pr.follower_time
                >= pr.clearance
            )
            prospect = np.where(gt_l < pr.look_ahead, np.minimum(vt_l, vmax), vmax)
            gain = prospect - own_speed
            if overtake:
                # The left lane carries oncoming traffic: out only to pass, back when clear.
                if side == 1:
                    ok = self._pass_ok(v, ds, v_j, oncoming, g_l, v_l, half, params)
                    gain = np.where(ok & (g_l < pr.look_ahead) & (v_l < vmax - pr.gain), 1e3, 0.0)
                else:
                    # Back once past the car, or at once if the pass can no longer end in time.
                    passed = ~(gt_l < pr.look_ahead)
                    late = ~self._pass_ok(v, ds, v_j, oncoming, gt_l, vt_l, half, params, 0.0)
                    gain = np.where(clear & (passed | late), 1e3, 0.0)
            ok_side = (flag > 0.5) & clear & ~changing & (gain > best_gain)
            best_side = np.where(ok_side, side, best_side)
            best_gain = np.where(ok_side, gain, best_gain)
        if self.agent == "agent1":
            actions = np.where(best_side > 0, A1_LEFT, np.where(best_side < 0, A1_RIGHT, STAY))
        else:
            actions = self._speed(v, g_l, v_l, params.idm.d0)
            # A lane change holds the speed: only when no braking is called for.
            lc = (best_side != 0) & ((actions == KEEP) | (actions == ACCEL2))
            actions = np.where(lc & (best_side > 0), LEFT, np.where(lc, RIGHT, actions))
            if overtake:
                # In the oncoming lane: hurry.
                in_left = (obs[:, 1] < 0.5) & (actions == KEEP)
                actions = np.where(in_left & (v < vmax), ACCEL2, actions)
        table = action_table(self.agent)
        press = table.lateral[actions]
        self._since[rows] = np.where(press != 0, 0, since + 1)
        self._last[rows] = np.where(press != 0, press, last)
        return actions

    def _speed(self, v: np.ndarray, gap: np.ndarray, v_l: np.ndarray, d0: float) -> np.ndarray:
        pr = self.params
        closing = np.where(np.isfinite(v_l), v - v_l, 0.0)
        room = np.maximum(gap - d0, 0.1)
        need = np.where(closing > 0.0, closing**2 / (2.0 * room), 0.0)
        headway = gap / np.maximum(v, 1.0)
        after = closing + 2.0
        room_after = np.maximum(room - closing - 1.0, 0.1)
        need_after = np.where(after > 0.0, after**2 / (2.0 * room_after), 0.0)
        out = np.full(len(v), KEEP, dtype=np.int64)
        accel = (headway > pr.free_headway) & (need_after < pr.soft_decel) & (v < 24.99)
        out[accel] = ACCEL2
        out[(need > pr.soft_decel) | (headway < pr.headway)] = BRAKE2
        out[(need > pr.hard_decel) | (gap < 1.0)] = BRAKE9
        return out

    def _pass_ok(
        self,
        v: np.ndarray,
        ds: np.ndarray,
        v_j: np.ndarray,
        oncoming: np.ndarray,
        g_l: np.ndarray,
        v_l: np.ndarray,
        half: float,
        params: object,
        margin: float | None = None,
    ) -> np.ndarray:
        """Whether a pass of the leader ends ``pass_margin`` before any oncoming car."""
        acc = 2.0
        vmax = 25.0
        rel = np.where(np.isfinite(g_l), g_l + 2.0 * half + 5.0, 0.0)
        vl = np.where(np.isfinite(v_l), v_l, 0.0)
        # Time to gain ``rel`` on the leader, accelerating at ``acc`` up to vmax.
        t = np.zeros(len(v))
        x = np.zeros(len(v))
        vv = v.copy()
        done = rel <= 0.0
        for _ in range(600):
            if done.all():
                break
            a = acc if self.agent == "agent2" else 0.7 * (1.0 - (vv / vmax) ** 4)
            vn = np.minimum(vv + a * 0.1, vmax)
            x = np.where(done, x, x + (0.5 * (vv + vn) - vl) * 0.1)
            t = np.where(done, t, t + 0.1)
            vv = np.where(done, vv, vn)
            done |= x >= rel
        t_pass = np.where(done, t + 3.0, np.inf)
        closing = v[:, None] - v_j
        meet = np.where(oncoming & (ds > 0.0), (ds - half) / np.maximum(closing, 1.0), np.inf)
        margin = self.params.pass_margin if margin is None else margin
        return t_pass + margin < meet.min(axis=1)


@dataclass(frozen=True)
class PlannerParams:
    """Search of :class:`LookaheadPlanner`."""

    horizon: float = 8.0
    """Length of each candidate rollout [s]."""
    collision_cost: float = 1000.0
    """Cost of a rollout that crashes or leaves the road, in reward units [-]."""
    near_cost: float = 10.0
    """Cost per decision with a near collision (the env's penalty) [-]."""
    lane_change_cost: float = 0.2
    """Cost of a lane-change press now: a tie-breaker against needless presses (p̃ does not
    count the env's −1 per press) [-]."""
    brake_cost: float = 0.2
    """Cost of braking now at 9 m/s² (scaled down for milder braking): a tie-breaker
    against needless hard braking when the rollouts score alike [-]."""
    tail: float = 8.0
    """The speed at the end of a rollout counts as progress for this much longer, so that a
    lane change that pays off only after the horizon still scores [s]."""
    stranded_cost: float = 1000.0
    """Overtaking: cost of a rollout that ends with the setpoint still in the oncoming lane."""
    exposure_cost: float = 0.3
    """Overtaking: cost per decision with the setpoint in the oncoming lane, so that the
    planner changes back now rather than leave it to a later decision [-]."""
    search: str = "idm"
    """Continuations after the first action: ``"idm"`` (the IDM, or +2 m/s² while it would
    not brake, changing back when the gap allows) or ``"shield"`` (those, and the lookahead
    shield's follow / brake / pass, plus a close-up at +2 m/s² then a pull-out at each
    decision of ``pull_out_at``: a search that can close up and then pull out;
    docs/baselines.md) [-]."""
    pull_out_at: tuple[int, ...] = (1, 2, 3, 5)
    """``search="shield"``: decisions after the first at which a close-up continuation
    presses left [-]."""
    pass_clear: float = PASSED
    """Overtaking: a pass continuation changes back once no car in the right lane is this
    close ahead of the truck's front [m]; it must exceed the gap at which the truck pulls
    out, or the pass changes back before it has begun."""
    planned_costs: bool = False
    """``search="shield"``: a close-up's later pull-out pays the lane-change cost (and the
    first decision's exposure cost) as a pull-out now does; without it a pull-out always
    looks cheaper one decision later, and the planner keeps putting it off [-]."""
    stranded: str = "always"
    """Overtaking: when a rollout that ends in the oncoming lane is stranded: ``"always"``,
    or ``"meets"`` only where an oncoming car, at its speed and the truck at its own, would
    meet the truck before the episode ends (the oracle knows every car there is) [-]."""

    def __post_init__(self) -> None:
        if self.search not in ("idm", "shield"):
            raise ParamError(
                f"planner.search={self.search!r} is not allowed: choose one of idm, shield"
            )
        if self.stranded not in ("always", "meets"):
            raise ParamError(
                f"planner.stranded={self.stranded!r} is not allowed: choose one of always, meets"
            )


CEILING_PASS_CLEAR = 200.0
"""[m]: the ceiling's pass changes back only once the passed car is behind, not while it is
still more than 20 m ahead (where the truck may pull out from)."""


def ceiling_params(horizon: float) -> PlannerParams:
    """The close-up search scored for p̃: the planner that bounds the learned agents.

    ``search="shield"`` with the distance within the horizon as its value (``tail`` 0: a
    final speed that the truck cannot hold behind its leader is worth nothing), a near
    collision at 1 instead of the env's 10 (p̃ does not count it), the pass's return once the
    passed car is behind, pull-outs charged alike whenever they are planned, and a rollout
    stranded in the oncoming lane only where an oncoming car would still meet the truck
    within the episode. Tuned on the tuning seeds (docs/baselines.md).

    Args:
        horizon: each rollout's length [s].
    """
    return PlannerParams(
        horizon=horizon,
        search="shield",
        tail=0.0,
        near_cost=1.0,
        pass_clear=CEILING_PASS_CLEAR,
        planned_costs=True,
        stranded="meets",
    )


class LookaheadPlanner:
    """Receding-horizon search over repeated-action sequences, with the simulator as model.

    At each decision it copies the state of the active rows once per candidate. A candidate
    is a first action followed by a continuation held for the rest of the horizon: the
    IDM ("idm"), or for Agent2 also +2 m/s² while the IDM would not brake ("brisk"). In the
    overtaking case both continuations change back from the oncoming lane as soon as the gap
    allows it. All candidates of all rows are rolled out together by the batched kernel.
    The score is the env's reward over the horizon (progress Δd/25 m, near-collision and
    lane-change penalties) minus a large cost for a crash, and the first action of the best
    candidate is executed.

    It is an oracle: the copies hold the other cars' future desired-speed trajectories.

    Args:
        agent: the action space it acts in.
        params: the search; default :class:`PlannerParams`.
        name: shown in tables; default ``planner-<agent>-<horizon>s[-<search>]``.
    """

    CONTINUATIONS: ClassVar[dict[tuple[str, str], tuple[tuple[str, float], ...]]] = {
        ("agent1", "highway"): (("idm", 0.0),),
        ("agent2", "highway"): (("idm", 0.0), ("brisk", 0.0)),
        # Overtaking: back from the oncoming lane as soon as possible (an abort), or once
        # the passed car is behind (a pass).
        ("agent1", "overtake"): (("idm", 0.0), ("idm", PASSED)),
        ("agent2", "overtake"): (("idm", 0.0), ("brisk", 0.0), ("brisk", PASSED)),
    }

    def __init__(
        self, agent: str = "agent2", params: PlannerParams | None = None, name: str | None = None
    ) -> None:
        _check_agent(agent)
        self.agent = agent
        self.params = params or PlannerParams()
        search = "" if self.params.search == "idm" else f"-{self.params.search}"
        self.name = name or f"planner-{agent}-{self.params.horizon:g}s{search}"
        self._n_actions = len(ACTION_NAMES[agent])
        self.decisions = 0
        """Decisions taken (rows times calls), for the time per decision."""

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """The first action of the best candidate, per row."""
        score = self._idm_scores(sim, rows)
        if self.params.search == "shield":
            score = np.maximum(score, self._shield_scores(sim, rows))
        # The first action wins ties: actions are ordered with "keep"/"stay" first.
        self.decisions += len(rows)
        return np.argmax(score, axis=0).astype(np.int64)

    def _idm_scores(self, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """Per action and row ``(n_actions, len(rows))``: its best ``"idm"`` candidate's score."""
        pr = self.params
        table = action_table(self.agent)
        sc = sim.params.scenario
        conts = self.CONTINUATIONS[self.agent, sc.kind]
        candidates = [
            (a, c, pr.pass_clear if r == PASSED else r)
            for a in range(self._n_actions)
            for c, r in conts
        ]
        k_n = len(candidates)
        n = len(rows)
        veh = np.repeat(sim.veh[None], k_n, axis=0)
        ego = np.repeat(sim.ego[None], k_n, axis=0)
        q = np.zeros(Q_COLS)
        q[Q_RANGE], q[Q_HORIZON], q[Q_RETURN_GAP] = 1e9, 60.0, 5.0
        q[Q_ONCOMING_LANE] = sc.n_lanes - 1 if sc.kind == "overtake" else -1
        d0 = ego[:, rows, E_DIST].copy()
        near0 = ego[:, rows, E_NEAR_COUNT].copy()
        steps = max(1, round(pr.horizon / sim.params.decision_interval))
        first = np.array([a for a, _, _ in candidates])
        exposed = np.zeros((k_n, n))
        rollout(
            veh,
            ego,
            sim.starts,
            sim.speeds,
            rows,
            sim.p,
            q,
            table.lateral[first].astype(np.int64),
            table.accel[first].astype(float),
            table.use_idm[first].astype(bool),
            np.array([c == "brisk" for _, c, _ in candidates]),
            np.array([r for _, _, r in candidates], dtype=float),
            steps,
            int(q[Q_ONCOMING_LANE]),
            exposed,
        )
        crashed = (ego[:, rows, E_COLL] != 0.0) | (ego[:, rows, E_OFF] != 0.0)
        score = (ego[:, rows, E_DIST] - d0 + pr.tail * veh[:, rows, 0, V_V]) / 25.0
        score -= pr.near_cost * (ego[:, rows, E_NEAR_COUNT] - near0)
        score -= pr.collision_cost * crashed
        if sc.kind == "overtake":
            stranded = self._stranded(veh[:, rows], ego[:, rows], sc.n_lanes - 1, sc.d_max)
            score -= pr.stranded_cost * (stranded & ~crashed) + pr.exposure_cost * exposed
        score -= pr.lane_change_cost * (table.lateral[first] != 0)[:, None]
        hard = np.maximum(-table.accel[first] * ~table.use_idm[first], 0.0) / 9.0
        score -= pr.brake_cost * hard[:, None]
        per_action = np.full((self._n_actions, n), -np.inf)
        for k, a in enumerate(first):
            per_action[a] = np.maximum(per_action[a], score[k])
        return per_action

    def _stranded(
        self, veh: np.ndarray, ego: np.ndarray, oncoming: int, d_max: float
    ) -> np.ndarray:
        """Where rollouts (``veh[..., N, V_COLS]``, ``ego[..., E_COLS]``) end stranded."""
        out = ego[..., E_SET] == oncoming
        if self.params.stranded == "meets":
            # The gap from the truck's rear axle (its front is about 4 m ahead of it) closes
            # at both speeds; the truck has d_max - distance left to drive.
            x, v = veh[..., :1, V_X], veh[..., :1, V_V]
            gap = veh[..., 1:, V_X] - x
            meet = gap * v / np.maximum(v + veh[..., 1:, V_V], 1e-3)
            to_go = (d_max - ego[..., E_DIST])[..., None]
            live = (veh[..., 1:, V_ACTIVE] != 0.0) & (veh[..., 1:, V_DIR] < 0.0) & (gap > -20.0)
            out &= (live & (meet < to_go)).any(axis=-1)
        return out

    def _shield_scores(self, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """``search="shield"``: every action × the shield's continuations and the pull-outs.

        Each candidate is rolled out on an oracle copy of the rows (the cars' own future
        speed trajectories) by :func:`~truck_lanes.sim.lookahead.shield_rollout`; the score is
        :meth:`act`'s with the exposure of the first decision only, and an action scores its
        best continuation.
        """
        pr = self.params
        table = action_table(self.agent)
        sc = sim.params.scenario
        overtake = sc.kind == "overtake"
        conts: list[tuple[int, int]] = [(FOLLOW, -1), (PASS, -1)]
        if self.agent == "agent2":
            conts.insert(1, (BRAKE, -1))
        conts += [(PASS, k) for k in pr.pull_out_at]
        n = len(rows)
        rows = np.asarray(rows, dtype=np.int64)
        oncoming = sc.n_lanes - 1 if overtake else -1
        q = np.zeros(Q_COLS)
        q[Q_RANGE], q[Q_MIN_GAP], q[Q_REACTION] = 1e9, 2.0, 1.0
        q[Q_ONCOMING_LANE] = oncoming
        steps = max(1, round(pr.horizon / sim.params.decision_interval))
        # Read-only in the rollouts: one copy of the rows' trajectories serves every candidate.
        starts, speeds = sim.starts[rows], sim.speeds[rows]
        d0 = sim.ego[rows, E_DIST]
        near0 = sim.ego[rows, E_NEAR_COUNT]
        best = np.full((self._n_actions, n), -np.inf)
        survived = np.zeros(n)
        ok = np.zeros(n, dtype=np.bool_)
        for a in range(self._n_actions):
            for cont, pull in conts:
                veh, ego = sim.veh[rows].copy(), sim.ego[rows].copy()
                shield_rollout(
                    veh, ego, starts, speeds, sim.p, q,
                    np.full(n, table.lateral[a], dtype=np.int64), np.full(n, table.accel[a]),
                    np.full(n, table.use_idm[a], dtype=np.bool_), np.full(n, cont, dtype=np.int64),
                    np.full(n, pull, dtype=np.int64), True, self.agent == "agent2", oncoming,
                    pr.pass_clear, steps, survived, ok,
                )  # fmt: skip
                crashed = (ego[:, E_COLL] != 0.0) | (ego[:, E_OFF] != 0.0)
                score = (ego[:, E_DIST] - d0 + pr.tail * veh[:, 0, V_V]) / 25.0
                score -= pr.near_cost * (ego[:, E_NEAR_COUNT] - near0)
                score -= pr.collision_cost * crashed
                if overtake:
                    stranded = self._stranded(veh, ego, oncoming, sc.d_max)
                    score -= pr.stranded_cost * (stranded & ~crashed)
                    # The first decision's exposure: change back now, not at a later one.
                    out_now = sim.ego[rows, E_SET] + table.lateral[a] == oncoming
                    score -= pr.exposure_cost * out_now
                    if pr.planned_costs and pull >= 1:
                        score -= pr.exposure_cost * ~out_now
                if pr.planned_costs and pull >= 1:
                    score -= pr.lane_change_cost
                best[a] = np.maximum(best[a], score)
        best -= pr.lane_change_cost * (table.lateral != 0)[:, None]
        hard = np.maximum(-table.accel * ~table.use_idm, 0.0) / 9.0
        best -= pr.brake_cost * hard[:, None]
        return best
