"""Rollouts of the lookahead shield (docs/safety.md): does a decision leave an escape?

A *candidate* is a first command followed by a *continuation* (a rule that picks one
command per later decision, within the agent's own action space), simulated in a *future*:
a copy of the sensed part of the state in which every car's desired speed is one constant.
The candidates of all rows, all continuations and all futures are rows of one state array
that :func:`~truck_lanes.sim.core.command` and :func:`~truck_lanes.sim.core.advance`
advance together, the very kernels that run the episodes.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from truck_lanes.sim.core import advance, command
from truck_lanes.sim.layout import (
    E_COLL,
    E_DIST,
    E_DONE,
    E_OFF,
    E_SET,
    E_TIME,
    P_DMAX,
    P_DT,
    P_NSUB,
    P_TIME_LIMIT,
    P_VMAX,
    V_ACTIVE,
    V_PTR,
    V_V,
    V_V0,
    V_X,
    ego_extent,
)
from truck_lanes.sim.leaders import ego_idm, ego_idm_towards, neighbour_in_lane
from truck_lanes.sim.shield import return_right

# Continuations.
FOLLOW, BRAKE, PASS = range(3)
"""``FOLLOW``: the IDM's speed (Agent1), or for Agent2 its action nearest the IDM: keep, or
the mildest braking at least as strong as the IDM's; from the oncoming lane, back as soon as
the gaps allow (an abort). ``BRAKE`` (Agent2): −9 m/s², back from the oncoming lane as soon
as the gaps allow. ``PASS``: +2 m/s² (Agent2) or the IDM (Agent1) while the IDM would not
brake, back once the passed car is behind and the gaps allow."""


@njit(cache=True)
def bottom_speed(v: float, ranges: np.ndarray) -> float:
    """The lowest desired speed that a car now driving at ``v`` may have [m/s].

    A car drives at or below its desired speed, or slows towards it, so its desired speed
    lies in a range ``(low, high)`` of ``ranges`` whose ``high`` is at least ``v`` (or above
    every range, in the highest's): the lowest ``low`` of those, never above ``v``.
    """
    lo = np.inf
    top_lo, top_hi = 0.0, -np.inf
    for i in range(ranges.shape[0]):
        if ranges[i, 1] >= v:
            lo = min(lo, ranges[i, 0])
        if ranges[i, 1] > top_hi:
            top_lo, top_hi = ranges[i, 0], ranges[i, 1]
    if np.isinf(lo):
        lo = top_lo
    return min(v, lo)


@njit(cache=True)
def build_futures(
    veh: np.ndarray,
    ego: np.ndarray,
    rows: np.ndarray,
    p: np.ndarray,
    sensor_range: float,
    future_speed: np.ndarray,
    ranges: np.ndarray,
    reps: int,
    veh_out: np.ndarray,
    ego_out: np.ndarray,
    speeds_out: np.ndarray,
) -> None:
    """Copy each row ``reps`` times, once per future, with only the sensed cars.

    Copy ``m = (r * reps + i) * F + f`` holds row ``rows[r]`` in future ``f``: cars whose
    centre is over ``sensor_range`` from the ego's centre are removed, and each sensed
    car's desired speed is ``future_speed[f]``, held for good (``speeds_out[m, j, 0]``, a
    one-segment trajectory). NaN: its current speed; negative: :func:`bottom_speed` of its
    current speed over the desired-speed ``ranges`` ``(R, 2)`` (low, high) [m/s].
    """
    n_f = future_speed.shape[0]
    for r in range(rows.shape[0]):
        b = rows[r]
        rear, front, _, _ = ego_extent(veh, ego, b, p)
        centre = 0.5 * (rear + front)
        for i in range(reps):
            for f in range(n_f):
                m = (r * reps + i) * n_f + f
                veh_out[m] = veh[b]
                ego_out[m] = ego[b]
                for j in range(1, veh.shape[1]):
                    veh_out[m, j, V_PTR] = 0.0
                    if veh[b, j, V_ACTIVE] == 0.0:
                        continue
                    if abs(veh[b, j, V_X] - centre) > sensor_range:
                        veh_out[m, j, V_ACTIVE] = 0.0
                        continue
                    v0 = future_speed[f]
                    if np.isnan(v0):
                        v0 = veh[b, j, V_V]
                    elif v0 < 0.0:
                        v0 = bottom_speed(veh[b, j, V_V], ranges)
                    speeds_out[m, j, 0] = v0
                    veh_out[m, j, V_V0] = v0


@njit(cache=True)
def shield_rollout(
    veh: np.ndarray,
    ego: np.ndarray,
    starts: np.ndarray,
    speeds: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    first_lateral: np.ndarray,
    first_accel: np.ndarray,
    first_idm: np.ndarray,
    continuation: np.ndarray,
    pull_at: np.ndarray,
    pass_free: bool,
    agent2: bool,
    oncoming_lane: int,
    pass_clear: float,
    steps: int,
    survived: np.ndarray,
    ok: np.ndarray,
) -> None:
    """Simulate every copy ``m`` for ``steps`` decisions: first its command, then its rule.

    At decision ``pull_at[m]`` (never where it is below 1) copy ``m`` presses left unless its
    setpoint is already the oncoming lane: with ``PASS`` as its rule, a close-up at +2 m/s²
    and then a pull-out, which the lookahead planner searches (the shield passes -1). With
    ``pass_free``, ``PASS`` in the oncoming lane accelerates by the IDM of that lane alone,
    not braking for the car it passes (the planner's pass; the shield's brakes for it).

    Writes ``survived[m]``, the simulated time before a collision or an off-road press
    (``steps`` decision intervals for a copy that survives) [s], and ``ok[m]``: it survived
    and, where ``oncoming_lane >= 0``, ends with the setpoint out of the oncoming lane. A copy whose
    episode would end (d_max or the time limit) before the horizon survives: nothing after
    the end counts.
    """
    n = veh.shape[0]
    rows = np.arange(n)
    lateral = np.zeros(n, dtype=np.int64)
    accel = np.zeros(n)
    use_idm = np.zeros(n, dtype=np.bool_)
    back_now = np.zeros(n, dtype=np.int64)
    back_passed = np.zeros(n, dtype=np.int64)
    live = np.ones(n, dtype=np.bool_)
    ended = np.zeros(n, dtype=np.bool_)
    t0 = np.empty(n)
    interval = p[P_DT] * p[P_NSUB]
    for m in range(n):
        survived[m] = steps * interval
        t0[m] = ego[m, E_TIME]
    for t in range(steps):
        if t == 0:
            for m in range(n):
                lateral[m] = first_lateral[m]
                accel[m] = first_accel[m]
                use_idm[m] = first_idm[m]
        else:
            if oncoming_lane >= 0:
                return_right(veh, ego, rows, p, q, 0.0, back_now)
                return_right(veh, ego, rows, p, q, pass_clear, back_passed)
            for m in range(n):
                if not live[m]:
                    continue
                c = continuation[m]
                rear, front, lo, hi = ego_extent(veh, ego, m, p)
                if pass_free and c == PASS and int(ego[m, E_SET]) == oncoming_lane:
                    lead = neighbour_in_lane(veh, m, oncoming_lane, 0.5 * (rear + front), True, -1)
                    a_idm = ego_idm_towards(veh, m, lead, front, p[P_VMAX], p)
                else:
                    a_idm = ego_idm(veh, ego, m, rear, front, lo, hi, p)
                lat = 0
                if oncoming_lane >= 0:
                    lat = back_passed[m] if c == PASS else back_now[m]
                if t == pull_at[m] and int(ego[m, E_SET]) != oncoming_lane:
                    lat = 1
                lateral[m] = lat
                if not agent2:
                    use_idm[m] = True
                    accel[m] = 0.0
                    continue
                use_idm[m] = False
                if lat != 0:
                    accel[m] = 0.0  # an Agent2 lane change holds the speed
                elif c == BRAKE:
                    accel[m] = -9.0
                elif c == PASS and a_idm >= 0.0:
                    accel[m] = 2.0
                elif a_idm >= 0.0:
                    accel[m] = 0.0
                elif a_idm >= -2.0:
                    accel[m] = -2.0
                else:
                    accel[m] = -9.0
        command(ego, rows, lateral, accel, use_idm, p)
        advance(veh, ego, starts, speeds, rows, p)
        for m in range(n):
            if live[m] and (ego[m, E_COLL] != 0.0 or ego[m, E_OFF] != 0.0):
                live[m] = False
                survived[m] = ego[m, E_TIME] - t0[m]
            elif live[m] and (ego[m, E_DIST] >= p[P_DMAX] or ego[m, E_TIME] >= p[P_TIME_LIMIT]):
                live[m] = False
                ended[m] = True
                ego[m, E_DONE] = 1.0  # advance() skips it from now on
    for m in range(n):
        back = oncoming_lane < 0 or int(ego[m, E_SET]) != oncoming_lane
        ok[m] = ended[m] or (live[m] and back)
