"""Who is ahead and behind: the neighbour searches of the driver models, and IDM on them.

The cars' leaders (:func:`car_leader`), the ego's leaders (:func:`ego_idm`) and MOBIL's
neighbours (:func:`neighbour_in_lane`), on the state arrays of :mod:`truck_lanes.sim.layout`.

Every kernel here is inlined into its callers (numba's ``inline="always"``): they run for each
car in each integration step, and as calls they made a 1,000-episode evaluation 8–22 % slower.
Inlining costs about 4 s more of cold compile (docs/simulator.md, "Speed").
"""

from __future__ import annotations

import numpy as np
from numba import njit

from truck_lanes.sim.idm import idm_acceleration
from truck_lanes.sim.layout import (
    E_SET,
    P_A,
    P_AMIN,
    P_B,
    P_CAR_HL,
    P_D0,
    P_DELTA,
    P_NLANES,
    P_T,
    P_VMAX,
    V_ACTIVE,
    V_DIR,
    V_LANE,
    V_V,
    V_X,
    overlaps_lane,
)


@njit(cache=True, inline="always")
def car_idm(v: float, v0: float, gap: float, dv: float, has_leader: bool, p: np.ndarray) -> float:
    """IDM acceleration with the packed parameters [m/s²]."""
    return idm_acceleration(
        v, v0, gap, dv, has_leader, p[P_D0], p[P_T], p[P_A], p[P_B], p[P_DELTA], p[P_AMIN]
    )


@njit(cache=True, inline="always")
def neighbour_in_lane(
    veh: np.ndarray, b: int, lane: int, x_ref: float, ahead: bool, skip: int
) -> int:
    """Nearest same-direction car (dir +1) ahead of / behind ``x_ref`` in ``lane``, or -1.

    Used for the ego's leaders and MOBIL's followers; ``skip`` excludes one slot.
    """
    best, best_d = -1, 1e18
    for j in range(1, veh.shape[1]):
        if j == skip or veh[b, j, V_ACTIVE] == 0.0 or veh[b, j, V_DIR] < 0.0:
            continue
        if int(veh[b, j, V_LANE]) != lane:
            continue
        d = veh[b, j, V_X] - x_ref if ahead else x_ref - veh[b, j, V_X]
        if 0.0 < d < best_d:
            best, best_d = j, d
    return best


@njit(cache=True, inline="always")
def ego_idm_towards(
    veh: np.ndarray, b: int, leader: int, ego_front: float, v0: float, p: np.ndarray
) -> float:
    """Ego IDM acceleration towards car ``leader`` (or the free road if -1) [m/s²]."""
    v = veh[b, 0, V_V]
    if leader < 0:
        return car_idm(v, v0, 0.0, 0.0, False, p)
    gap = veh[b, leader, V_X] - p[P_CAR_HL] - ego_front
    return car_idm(v, v0, gap, v - veh[b, leader, V_V], True, p)


@njit(cache=True, inline="always")
def car_leader(
    veh: np.ndarray,
    b: int,
    j: int,
    ego_rear: float,
    ego_front: float,
    ego_lo: float,
    ego_hi: float,
    p: np.ndarray,
) -> tuple[bool, float, float]:
    """IDM leader of car ``j``: ``(found, gap, leader speed)``.

    The leader is the nearest vehicle ahead, in the car's direction of travel, whose body
    overlaps the car's lane: so a car brakes for a truck that cuts in. Oncoming cars only
    follow oncoming cars (docs/simulator.md, "Longitudinal model: IDM").
    """
    d = veh[b, j, V_DIR]
    xj = veh[b, j, V_X]
    lane = int(veh[b, j, V_LANE])
    hl = p[P_CAR_HL]
    best_d, gap, v_l, found = 1e18, 0.0, 0.0, False
    for k in range(1, veh.shape[1]):
        if k == j or veh[b, k, V_ACTIVE] == 0.0 or veh[b, k, V_DIR] != d:
            continue
        if int(veh[b, k, V_LANE]) != lane:
            continue
        ahead = (veh[b, k, V_X] - xj) * d
        if 0.0 < ahead < best_d:
            best_d, gap, v_l, found = ahead, ahead - 2.0 * hl, veh[b, k, V_V], True
    if d > 0.0 and overlaps_lane(ego_lo, ego_hi, lane, p):
        ahead = 0.5 * (ego_rear + ego_front) - xj
        if 0.0 < ahead < best_d:
            gap, v_l, found = ego_rear - (xj + hl), veh[b, 0, V_V], True
    return found, gap, v_l


@njit(cache=True, inline="always")
def ego_idm(
    veh: np.ndarray,
    ego: np.ndarray,
    b: int,
    rear: float,
    front: float,
    lo: float,
    hi: float,
    p: np.ndarray,
) -> float:
    """IDM acceleration of the ego [m/s²]: the minimum over its leaders.

    The leaders are those of the setpoint lane and of every lane that the ego's body
    ``[lo, hi]`` overlaps, so the truck brakes for both lanes while it changes.
    """
    centre = 0.5 * (rear + front)
    v0 = p[P_VMAX]
    setpoint = int(ego[b, E_SET])
    acc = ego_idm_towards(
        veh, b, neighbour_in_lane(veh, b, setpoint, centre, True, -1), front, v0, p
    )
    for lane in range(int(p[P_NLANES])):
        if lane != setpoint and overlaps_lane(lo, hi, lane, p):
            leader = neighbour_in_lane(veh, b, lane, centre, True, -1)
            acc = min(acc, ego_idm_towards(veh, b, leader, front, v0, p))
    return acc
