"""Compiled checks of the safety layer (docs/safety.md): is a decision safe to execute?

The checks see what the truck can sense: every vehicle whose centre is within the sensor
range of the ego's centre, with its true position and speed. They reuse the IDM and the
neighbour search of :mod:`truck_lanes.sim.layout`, so "the IDM's braking" here is the very
acceleration the simulator would apply.

The layer's thresholds arrive packed in a float64 vector ``q`` (indices ``Q_*``), the way the
simulator's parameters arrive in ``p``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from truck_lanes.sim.layout import (
    E_SET,
    P_A,
    P_B,
    P_BSAFE,
    P_CAR_HL,
    P_D0,
    P_DELTA,
    P_DT,
    P_NLANES,
    P_NSUB,
    P_VMAX,
    V_ACTIVE,
    V_DIR,
    V_LANE,
    V_V,
    V_V0,
    V_X,
    ego_extent,
    overlaps_lane,
)
from truck_lanes.sim.leaders import car_idm, ego_idm_towards, neighbour_in_lane

# Packed safety thresholds.
(
    Q_RANGE,
    Q_HEADWAY,
    Q_MIN_GAP,
    Q_REACTION,
    Q_CHANGE_TIME,
    Q_PASS_MARGIN,
    Q_RETURN_GAP,
    Q_ONCOMING_LANE,
    Q_HORIZON,
) = range(9)
Q_COLS = 9

# Verdicts of :func:`check_lane_changes` and :func:`check_headway`.
OK, OFF_ROAD, LANE_GAP, ONCOMING, HEADWAY = range(5)


@njit(cache=True)
def _sensed(veh: np.ndarray, b: int, j: int, centre: float, q: np.ndarray) -> bool:
    return j >= 0 and abs(veh[b, j, V_X] - centre) <= q[Q_RANGE]


@njit(cache=True)
def target_lane_safe(
    veh: np.ndarray, ego: np.ndarray, b: int, target: int, p: np.ndarray, q: np.ndarray
) -> bool:
    """Whether the gaps of same-direction lane ``target`` admit the ego now.

    The new follower's IDM braking must stay under MOBIL's b_safe, as MOBIL computes it;
    the gap to the new leader must stay above ``Q_MIN_GAP`` while the ego, after a reaction
    time at constant speed, brakes at b_safe to the leader's speed. Both gaps must be
    positive: a car alongside fails.
    """
    rear, front, _, _ = ego_extent(veh, ego, b, p)
    centre = 0.5 * (rear + front)
    v_e = veh[b, 0, V_V]
    b_safe = p[P_BSAFE]
    hl = p[P_CAR_HL]
    lead = neighbour_in_lane(veh, b, target, centre, True, -1)
    if _sensed(veh, b, lead, centre, q):
        gap = veh[b, lead, V_X] - hl - front
        dv = v_e - veh[b, lead, V_V]
        closure = 0.0
        if dv > 0.0:
            closure = dv * q[Q_REACTION] + dv * dv / (2.0 * b_safe)
        if gap <= 0.0 or gap - closure < q[Q_MIN_GAP]:
            return False
    foll = neighbour_in_lane(veh, b, target, centre, False, -1)
    if _sensed(veh, b, foll, centre, q):
        v_f = veh[b, foll, V_V]
        gap = rear - (veh[b, foll, V_X] + hl)
        if gap <= 0.0:
            return False
        if car_idm(v_f, veh[b, foll, V_V0], gap, v_f - v_e, True, p) <= -b_safe:
            return False
    return True


@njit(cache=True)
def pass_time_ok(
    veh: np.ndarray, ego: np.ndarray, b: int, target: int, p: np.ndarray, q: np.ndarray
) -> bool:
    """Whether a pass through oncoming lane ``target`` ends before the first oncoming car.

    The ego is modelled on the IDM's free-road acceleration (the oncoming lane has no
    leader for it), the car it passes (its leader in the current setpoint lane) and the
    oncoming cars at their current speeds. The pass ends when the ego's rear bumper is
    ``Q_RETURN_GAP`` ahead of that car's front bumper, plus ``Q_CHANGE_TIME`` for the change
    back. It must end ``Q_PASS_MARGIN`` before the ego's front meets an oncoming car's.
    """
    rear, front, _, _ = ego_extent(veh, ego, b, p)
    centre = 0.5 * (rear + front)
    hl = p[P_CAR_HL]
    current = int(ego[b, E_SET])
    lead = neighbour_in_lane(veh, b, current, centre, True, -1)
    has_lead = _sensed(veh, b, lead, centre, q)
    x_l = veh[b, lead, V_X] + hl if has_lead else 0.0
    v_l = veh[b, lead, V_V] if has_lead else 0.0
    dt = p[P_DT]
    v = veh[b, 0, V_V]
    vmax = p[P_VMAX]
    t = 0.0
    t_pass = q[Q_CHANGE_TIME] if not has_lead else -1.0
    t_meet = 1e18
    while t < q[Q_HORIZON] and (t_pass < 0.0 or t < t_pass + q[Q_PASS_MARGIN]):
        # Travel since the decision, and whether an oncoming car's front has reached ours.
        for j in range(1, veh.shape[1]):
            if veh[b, j, V_ACTIVE] == 0.0 or veh[b, j, V_DIR] > 0.0:
                continue
            if int(veh[b, j, V_LANE]) != target or not _sensed(veh, b, j, centre, q):
                continue
            if veh[b, j, V_X] - hl - veh[b, j, V_V] * t <= front and t < t_meet:
                t_meet = t
        if t_meet < 1e18:
            break
        if t_pass < 0.0 and rear >= x_l + v_l * t + q[Q_RETURN_GAP]:
            t_pass = t + q[Q_CHANGE_TIME]
        acc = p[P_A] * (1.0 - (v / vmax) ** p[P_DELTA])
        v_new = min(v + acc * dt, vmax)
        step = 0.5 * (v + v_new) * dt
        rear += step
        front += step
        v = v_new
        t += dt
    if t_pass < 0.0:
        return False
    return t_pass + q[Q_PASS_MARGIN] <= t_meet


@njit(cache=True)
def check_lane_changes(
    veh: np.ndarray,
    ego: np.ndarray,
    rows: np.ndarray,
    lateral: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    out: np.ndarray,
) -> None:
    """Verdict per row on a setpoint change ``lateral`` (±1, 0).

    OK, OFF_ROAD, LANE_GAP (:func:`target_lane_safe` fails) or ONCOMING
    (:func:`pass_time_ok` fails).
    """
    n_lanes = int(p[P_NLANES])
    oncoming = int(q[Q_ONCOMING_LANE])
    for k in range(rows.shape[0]):
        b = rows[k]
        out[k] = OK
        if lateral[k] == 0:
            continue
        target = int(ego[b, E_SET]) + int(lateral[k])
        if target < 0 or target >= n_lanes:
            out[k] = OFF_ROAD
        elif target == oncoming:
            if not pass_time_ok(veh, ego, b, target, p, q):
                out[k] = ONCOMING
        elif not target_lane_safe(veh, ego, b, target, p, q):
            out[k] = LANE_GAP


@njit(cache=True)
def check_headway(
    veh: np.ndarray,
    ego: np.ndarray,
    rows: np.ndarray,
    lateral: np.ndarray,
    accel: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    out: np.ndarray,
    idm_acc: np.ndarray,
) -> None:
    """Whether holding ``accel`` for one decision brings the ego inside the safe gap.

    The leaders are those of the ego's own IDM after the command: the nearest car ahead in
    the setpoint lane and, unless the command is a lane change, in every lane the body
    overlaps, if sensed. Each is assumed
    to keep its speed. The safe gap is the IDM's desired gap
    ``d0 + max(0, v·T + v·Δv/(2√(ab)))`` with ``Q_HEADWAY`` as T, at the end of the
    interval. ``out`` gets HEADWAY where it fails and ``accel`` exceeds the IDM's own
    choice, else OK; ``idm_acc`` gets the IDM's acceleration towards those leaders [m/s²].
    """
    n_lanes = int(p[P_NLANES])
    interval = p[P_DT] * p[P_NSUB]
    vmax = p[P_VMAX]
    root_ab = 2.0 * math.sqrt(p[P_A] * p[P_B])
    for k in range(rows.shape[0]):
        b = rows[k]
        out[k] = OK
        rear, front, lo, hi = ego_extent(veh, ego, b, p)
        centre = 0.5 * (rear + front)
        setpoint = min(max(int(ego[b, E_SET]) + int(lateral[k]), 0), n_lanes - 1)
        v = veh[b, 0, V_V]
        v_end = min(max(v + accel[k] * interval, 0.0), vmax)
        travel = 0.5 * (v + v_end) * interval
        acc_idm = ego_idm_towards(veh, b, -1, front, vmax, p)
        unsafe = False
        for lane in range(n_lanes):
            # A lane change is judged on the lane it enters; the lanes the body still
            # overlaps count again at the next decision, as they do in the ego's IDM.
            if lane != setpoint and (lateral[k] != 0 or not overlaps_lane(lo, hi, lane, p)):
                continue
            lead = neighbour_in_lane(veh, b, lane, centre, True, -1)
            if not _sensed(veh, b, lead, centre, q):
                continue
            acc_idm = min(acc_idm, ego_idm_towards(veh, b, lead, front, vmax, p))
            v_l = veh[b, lead, V_V]
            gap_end = veh[b, lead, V_X] - p[P_CAR_HL] - front + v_l * interval - travel
            s_star = p[P_D0] + max(0.0, v_end * q[Q_HEADWAY] + v_end * (v_end - v_l) / root_ab)
            if gap_end < s_star:
                unsafe = True
        idm_acc[k] = acc_idm
        if unsafe and accel[k] > acc_idm:
            out[k] = HEADWAY


@njit(cache=True)
def return_right(
    veh: np.ndarray,
    ego: np.ndarray,
    rows: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    clear_ahead: float,
    out: np.ndarray,
) -> None:
    """Per row, -1 where the ego should leave the oncoming lane now, else 0.

    It should once its setpoint is the oncoming lane, the lane to its right passes
    :func:`target_lane_safe`, and no car in that lane is ahead of the ego's front bumper
    by less than ``clear_ahead`` [m] (0: return as soon as the gaps allow, an abort). The
    lookahead planner's continuations use it.
    """
    oncoming = int(q[Q_ONCOMING_LANE])
    for k in range(rows.shape[0]):
        b = rows[k]
        out[k] = 0
        current = int(ego[b, E_SET])
        if current != oncoming or current == 0:
            continue
        if clear_ahead > 0.0:
            rear, front, _, _ = ego_extent(veh, ego, b, p)
            lead = neighbour_in_lane(veh, b, current - 1, 0.5 * (rear + front), True, -1)
            if lead >= 0 and veh[b, lead, V_X] - p[P_CAR_HL] - front < clear_ahead:
                continue
        if target_lane_safe(veh, ego, b, current - 1, p, q):
            out[k] = -1
