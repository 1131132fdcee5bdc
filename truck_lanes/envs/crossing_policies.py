"""Drivers of the crossing (TruckCrossing-v0): the reference, its baselines, a script.

- :class:`GapAcceptanceDriver`, the reference: IDM towards the stop line, a stop, then gap
  acceptance with the Highway Capacity Manual's critical headway for a heavy vehicle
  crossing a two-lane major street (docs/environments.md, "TruckCrossing-v0").
- :class:`EmptyRoadDriver`, the ``stay``-like baseline: the same, but it only goes once no
  car approaches within sight (what never collides, and what it costs).
- :class:`CrossingScriptedDriver`: a rule on the 27-float observation, in Agent2's
  longitudinal actions.
- :class:`CrossingPlanner`: the oracle, a receding-horizon search with the crossing's
  kernels as model (the highway's :class:`~truck_lanes.envs.baselines.LookaheadPlanner` for
  the crossing).

The first two act as Agent1 (action 0, the speed from IDM) and read the simulator state,
as the other cases' reference does; they release the truck's stop-line hold through
:meth:`~truck_lanes.sim.crossing.CrossingSim.hold`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from truck_lanes.envs.actions import action_table
from truck_lanes.sim.core import BatchedSim, command
from truck_lanes.sim.crossing import (
    X_FORCED_COUNT,
    X_HOLD,
    CrossingSim,
    crossing_advance,
    stop_line,
)
from truck_lanes.sim.layout import E_COLL, E_DIST, E_NEAR_COUNT, V_ACTIVE, V_DIR, V_V, V_X, V_Y

KEEP, BRAKE2, BRAKE9, ACCEL2 = range(4)


@dataclass(frozen=True)
class GapAcceptanceParams:
    """Gap acceptance of the reference driver (docs/environments.md, "TruckCrossing-v0").

    The critical headway is the Highway Capacity Manual's (HCM 6th ed., 2016, Chapter 20,
    TWSC intersections, Step 4): base 6.5 s for a minor-street through movement across a
    two-lane major street, plus the heavy-vehicle adjustment t_c,HV = 1.0 s for a major
    street with one lane per direction times P_HV = 1 (the truck is the heavy vehicle).
    """

    critical_gap: float = 7.5
    """Least lag, to the next car's arrival at the truck's path, that the driver accepts [s]."""
    at_line: float = 1.0
    """The truck is at the stop line once its front is this close to it [m] ..."""
    stopped_speed: float = 1.0
    """... and it is this slow [m/s]."""


def _crossing_sim(sim: BatchedSim) -> CrossingSim:
    if not isinstance(sim, CrossingSim):
        raise ValueError(
            f"this driver runs the crossing only, not scenario.kind={sim.params.scenario.kind!r}"
        )
    return sim


def lags(sim: CrossingSim, rows: np.ndarray) -> np.ndarray:
    """Per row, the time until the next car's front reaches the truck's path [s].

    0 while a car is in the path; infinite when every car has passed it. Each car at its
    current speed.
    """
    p = sim.params
    veh = sim.veh[rows, 1:]
    hl, hw_t = 0.5 * p.car.length, 0.5 * p.truck.width
    s = veh[..., V_DIR] * veh[..., V_Y]
    to_path = -hw_t - (s + hl)
    passed = (s - hl >= hw_t) | (veh[..., V_ACTIVE] == 0.0)
    t = np.where(to_path > 0.0, to_path / np.maximum(veh[..., V_V], 0.1), 0.0)
    return np.where(passed, np.inf, t).min(axis=1, initial=np.inf)


def sight(sim: CrossingSim, rows: np.ndarray) -> np.ndarray:
    """Per row, the distance of the nearest car that has not passed the truck's path [m]."""
    p = sim.params
    veh = sim.veh[rows, 1:]
    hl, hw_t = 0.5 * p.car.length, 0.5 * p.truck.width
    s = veh[..., V_DIR] * veh[..., V_Y]
    passed = (s - hl >= hw_t) | (veh[..., V_ACTIVE] == 0.0)
    return np.where(passed, np.inf, -s).min(axis=1, initial=np.inf)


class GapAcceptanceDriver:
    """The crossing's reference: IDM to the stop line, then gap acceptance (HCM).

    While held, the truck's IDM treats the stop line as a standing obstacle. Once the truck
    stands at the line, the driver releases it when the lag to the next conflicting car,
    from either direction, is at least the critical gap; released, the IDM drives on the
    free road and never stops again.

    Args:
        params: the gap acceptance; default :class:`GapAcceptanceParams`.
    """

    agent = "agent1"

    def __init__(self, params: GapAcceptanceParams | None = None) -> None:
        self.params = params or GapAcceptanceParams()
        default = self.params == GapAcceptanceParams()
        self.name = "reference" if default else f"gap-{self.params.critical_gap:g}s"

    def accept(self, sim: CrossingSim, rows: np.ndarray) -> np.ndarray:
        """Whether each row's traffic leaves a gap the driver accepts now."""
        return lags(sim, rows) >= self.params.critical_gap

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """Action 0 (IDM) for every row; releases the hold where a gap is accepted."""
        cs = _crossing_sim(sim)
        pr = self.params
        front = cs.veh[rows, 0, V_X] + cs.params.truck.front_from_rear_axle
        at_line = (front >= stop_line(cs.params) - pr.at_line) & (
            cs.veh[rows, 0, V_V] <= pr.stopped_speed
        )
        held = cs.cx[rows, X_HOLD] != 0.0
        go = held & at_line & self.accept(cs, rows)
        cs.hold(rows, held & ~go)
        return np.zeros(len(rows), dtype=np.int64)


class EmptyRoadDriver(GapAcceptanceDriver):
    """``stay`` at the crossing: stop at the line and go only when no car is within sight.

    "Within sight" is the observation's range Δs_max (250 m, 15 s at the fastest cars'
    speed, twice the reference's critical gap).
    """

    def __init__(self) -> None:
        super().__init__()
        self.name = "stay"

    def accept(self, sim: CrossingSim, rows: np.ndarray) -> np.ndarray:
        """Whether no car that has not passed is within Δs_max of the truck's path."""
        return sight(sim, rows) > sim.params.obs_range


@dataclass(frozen=True)
class CrossingScriptedParams:
    """Thresholds of :class:`CrossingScriptedDriver`, set by hand."""

    margin: float = 2.0
    """The truck must clear the far lane this long before the next car arrives [s]."""
    comfort: float = 2.0
    """The approach keeps a stop at the line within this deceleration [m/s²]."""


class CrossingScriptedDriver:
    """A rule on the observation alone, in the crossing's actions (Agent2's first four).

    It accelerates at +2 m/s² through the crossing once every approaching car arrives, at
    its observed speed, ``margin`` after the truck, accelerating, has cleared the priority
    road; it keeps to that decision (its only memory). Until then it approaches the stop
    line with the most acceleration that still lets it stop there at 2 m/s², and waits.

    Args:
        params: thresholds; default :class:`CrossingScriptedParams`.
    """

    agent = "agent2"

    def __init__(self, params: CrossingScriptedParams | None = None) -> None:
        self.params = params or CrossingScriptedParams()
        self.name = "scripted-crossing"
        self._sim: BatchedSim | None = None
        self._go = np.zeros(0, dtype=bool)

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """One action per row from the observation."""
        if sim is not self._sim:
            # A new batch of episodes: forget the old decisions.
            self._sim = sim
            self._go = np.zeros(sim.batch_size, dtype=bool)
        pr = self.params
        p = sim.params
        r_obs, v_max = p.obs_range, p.scenario.ego_max_speed
        v = obs[:, 0].astype(float) * v_max
        to_road = obs[:, 1].astype(float) * r_obs
        to_clear = obs[:, 2].astype(float) * r_obs
        ds = obs[:, 3::3].astype(float) * r_obs
        v_car = obs[:, 4::3].astype(float) * p.obs_speed
        present = obs[:, 5::3] != 0.0
        hl, hw_t = 0.5 * p.car.length, 0.5 * p.truck.width
        # Time for the trailer's rear to clear the far edge, accelerating at 2 m/s² to v_max.
        dist = np.maximum(to_clear + p.car.width, 0.0)
        t_full = (v_max - v) / 2.0
        d_full = v * t_full + t_full**2
        t_acc = (-v + np.sqrt(v**2 + 4.0 * dist)) / 2.0
        t_clear = np.where(dist <= d_full, t_acc, t_full + (dist - d_full) / v_max)
        approaching = present & (ds + hl + hw_t > 0.0)
        arrive = np.where(approaching, (ds - hl - hw_t) / np.maximum(v_car, 0.1), np.inf)
        go = arrive.min(axis=1, initial=np.inf) >= t_clear + pr.margin
        self._go[rows] |= go | (to_road <= 0.0)
        # Approach: the largest acceleration after which a 2 m/s² stop still ends at the line.
        stop_gap = to_road - p.crossing.stop_setback
        hold = np.full(len(rows), BRAKE9, dtype=np.int64)
        for action, a in ((BRAKE2, -2.0), (KEEP, 0.0), (ACCEL2, 2.0)):
            v_after = np.maximum(v + a, 0.0)
            moved = np.where(v + a >= 0.0, v + 0.5 * a, v**2 / (2.0 * max(-a, 1e-9)))
            room = stop_gap - moved
            ok = (room >= 0.0) & (v_after**2 <= 2.0 * pr.comfort * np.maximum(room, 0.0))
            hold = np.where(ok, action, hold)
        hold = np.where((v == 0.0) & (hold == BRAKE9), KEEP, hold)
        return np.where(self._go[rows], ACCEL2, hold).astype(np.int64)


@dataclass(frozen=True)
class CrossingPlannerParams:
    """Search of :class:`CrossingPlanner`."""

    horizon: float = 10.0
    """Length of each candidate rollout [s]: from standstill at the line the truck clears the
    far lane in about 5 s at +2 m/s², so a rollout sees the whole crossing."""
    collision_cost: float = 1000.0
    """Cost of a rollout that collides, in reward units [-]."""
    penalty_cost: float = 10.0
    """Cost per decision with a near collision or a forced braking (the env's penalties) [-]."""
    tail: float = 8.0
    """The speed at the end of a rollout counts as progress for this much longer [s]."""


class CrossingPlanner:
    """The crossing's oracle: receding-horizon search over held continuations.

    At each decision it copies the state of the active rows once per candidate: each of the
    four actions for the first decision, then held for the rest of the horizon one of *go*
    (+2 m/s²), *keep* (0 m/s²) or *wait* (the IDM that stops at the stop line and stays
    there). All candidates of all rows are rolled out together by the crossing's kernels.
    The score is the env's reward over the horizon (progress Δd/15 m, with the end speed as
    ``tail`` more seconds of progress, −10 per decision with a near collision or a forced
    braking) minus a large cost for a collision; the first action of the best candidate is
    executed (ties to the lower action, "keep" first).

    It is an oracle: the copies hold the cars' future desired-speed trajectories.

    Args:
        params: the search; default :class:`CrossingPlannerParams`.
    """

    agent = "agent2"
    CONTINUATIONS = (("go", 2.0, False), ("keep", 0.0, False), ("wait", 0.0, True))
    """(name, held acceleration [m/s²], the stop-line IDM) after the first decision."""

    def __init__(self, params: CrossingPlannerParams | None = None) -> None:
        self.params = params or CrossingPlannerParams()
        self.name = f"planner-crossing-{self.params.horizon:g}s"

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """The first action of the best candidate, per row."""
        cs = _crossing_sim(sim)
        pr = self.params
        table = action_table("agent2")
        n_actions = 4
        cands = [(a, c) for a in range(n_actions) for c in self.CONTINUATIONS]
        k_n, n = len(cands), len(rows)
        rows = np.asarray(rows, dtype=np.int64)

        def tile(x: np.ndarray) -> np.ndarray:
            return np.tile(x[rows], (k_n,) + (1,) * (x.ndim - 1))

        veh, ego, cx = tile(cs.veh), tile(cs.ego), tile(cs.cx)
        starts, speeds = tile(cs.starts), tile(cs.speeds)
        every = np.arange(k_n * n, dtype=np.int64)
        first = np.repeat([a for a, _ in cands], n)
        held = np.repeat([c[1] for _, c in cands], n)
        idm = np.repeat([c[2] for _, c in cands], n)
        cx[:, X_HOLD] = 1.0  # the "wait" IDM stops at the line; held commands ignore it
        lateral = np.zeros(k_n * n, dtype=np.int64)
        d0, pen0 = ego[:, E_DIST].copy(), ego[:, E_NEAR_COUNT] + cx[:, X_FORCED_COUNT]
        steps = max(1, round(pr.horizon / cs.params.decision_interval))
        for k in range(steps):
            if k == 0:
                command(ego, every, lateral, table.accel[first], table.use_idm[first], cs.p)
            else:
                command(ego, every, lateral, held, idm, cs.p)
            crossing_advance(veh, ego, cx, starts, speeds, every, cs.p, cs.q)
        progress = ego[:, E_DIST] - d0 + pr.tail * veh[:, 0, V_V]
        score = progress / cs.params.scenario.ego_max_speed / cs.params.decision_interval
        score -= pr.penalty_cost * (ego[:, E_NEAR_COUNT] + cx[:, X_FORCED_COUNT] - pen0)
        score -= pr.collision_cost * (ego[:, E_COLL] != 0.0)
        per_action = np.full((n_actions, n), -np.inf)
        for i, (a, _) in enumerate(cands):
            per_action[a] = np.maximum(per_action[a], score[i * n : (i + 1) * n])
        return np.argmax(per_action, axis=0).astype(np.int64)
