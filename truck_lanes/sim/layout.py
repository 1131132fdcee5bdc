"""Array layout of the batched simulation state, and the geometry helpers on it.

The state of ``B`` episodes with ``N`` vehicle slots each lives in two float64 arrays so that
one compiled kernel call advances all of them:

- ``veh[B, N, V_COLS]``: one row per vehicle; slot 0 is the ego. For a car the reference point
  is its centre; for the ego it is the tractor's rear axle (the kingpin).
- ``ego[B, E_COLS]``: ego-only and episode-level state.

Parameters are packed once into a float64 vector ``p`` (indices ``P_*``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from truck_lanes.sim.geometry import box_x_extent, box_y_extent
from truck_lanes.sim.idm import idm_acceleration
from truck_lanes.sim.params import SimParams

# Vehicle columns.
V_X, V_Y, V_V, V_DIR, V_LANE, V_ACTIVE, V_PTR, V_ACC, V_PSI, V_V0 = range(10)
V_COLS = 10

# Ego / episode columns.
(
    E_PSI2,
    E_STEER,
    E_SET,
    E_LC,
    E_ACMD,
    E_IDM,
    E_DIST,
    E_TIME,
    E_X0,
    E_COLL,
    E_OFF,
    E_NEAR,
    E_DONE,
    E_LANE,
    E_NEAR_COUNT,
    E_COLL_WITH,
) = range(16)
E_COLS = 16

# Packed parameters.
(
    P_D0,
    P_T,
    P_A,
    P_B,
    P_DELTA,
    P_AMIN,
    P_VMAX,
    P_LANE_W,
    P_NLANES,
    P_L1,
    P_L2,
    P_TR_FRONT,
    P_TR_REAR,
    P_TL_FRONT,
    P_TL_REAR,
    P_TRUCK_HW,
    P_CAR_HL,
    P_CAR_HW,
    P_KF,
    P_KN,
    P_KI,
    P_KI_EXP,
    P_KI_VREF,
    P_KI_VMIN,
    P_NEAR_PT,
    P_FAR_T,
    P_FAR_MIN,
    P_MAX_STEER,
    P_MAX_RATE,
    P_DONE_LAT,
    P_DONE_HEAD,
    P_DT,
    P_NSUB,
    P_NEAR_COLL,
    P_RAMP,
    P_POLITE,
    P_ATH,
    P_BSAFE,
    P_OBS_DS,
    P_OBS_DV,
    P_DMAX,
    P_OBS_SETPOINT,
) = range(42)
P_COLS = 42


def pack_params(params: SimParams) -> np.ndarray:
    """Pack the parameters the kernels need into one float64 vector."""
    p = np.zeros(P_COLS)
    i, s, lat, tr, car = params.idm, params.scenario, params.lateral, params.truck, params.car
    p[P_D0], p[P_T], p[P_A], p[P_B], p[P_DELTA], p[P_AMIN] = i.d0, i.T, i.a, i.b, i.delta, i.a_min
    p[P_VMAX], p[P_LANE_W], p[P_NLANES] = s.ego_max_speed, s.lane_width, s.n_lanes
    p[P_L1], p[P_L2] = tr.wheelbase, tr.trailer_wheelbase
    p[P_TR_FRONT], p[P_TR_REAR] = tr.wheelbase + tr.front_overhang, tr.rear_overhang
    p[P_TL_FRONT], p[P_TL_REAR] = tr.trailer_front, tr.trailer_rear
    p[P_TRUCK_HW], p[P_CAR_HL], p[P_CAR_HW] = tr.width / 2, car.length / 2, car.width / 2
    p[P_KF], p[P_KN] = lat.k_far, lat.k_near
    p[P_KI], p[P_KI_EXP] = lat.k_int_ref, lat.k_int_exponent
    p[P_KI_VREF], p[P_KI_VMIN] = lat.v_ref, lat.v_sched_min
    p[P_NEAR_PT], p[P_FAR_T], p[P_FAR_MIN] = lat.near_distance, lat.far_time, lat.far_min
    p[P_MAX_STEER], p[P_MAX_RATE] = lat.max_steer, lat.max_steer_rate
    p[P_DONE_LAT], p[P_DONE_HEAD] = lat.done_lateral_error, lat.done_heading_error
    p[P_DT], p[P_NSUB], p[P_NEAR_COLL] = params.dt, params.substeps, params.near_distance
    p[P_RAMP] = params.traffic.ramp_length
    m = params.mobil
    p[P_POLITE], p[P_ATH], p[P_BSAFE] = m.politeness, m.a_th, m.b_safe
    p[P_OBS_DS], p[P_OBS_DV], p[P_DMAX] = params.obs_range, params.obs_speed, s.d_max
    p[P_OBS_SETPOINT] = 1.0 if params.obs_lane_flags == "setpoint" else 0.0
    return p


@njit(cache=True)
def body_box(
    x: float, y: float, psi: float, front: float, rear: float, half_width: float
) -> tuple[float, float, float, float, float]:
    """Box ``(cx, cy, psi, half_length, half_width)`` of one body.

    The body reaches ``front`` ahead of and ``rear`` behind its reference point ``(x, y)``
    along its heading ``psi``.
    """
    off = 0.5 * (front - rear)
    return x + off * math.cos(psi), y + off * math.sin(psi), psi, 0.5 * (front + rear), half_width


@njit(cache=True)
def tractor_box(veh: np.ndarray, b: int, p: np.ndarray) -> tuple[float, float, float, float, float]:
    """Tractor box, about the rear axle."""
    return body_box(
        veh[b, 0, V_X], veh[b, 0, V_Y], veh[b, 0, V_PSI], p[P_TR_FRONT], p[P_TR_REAR], p[P_TRUCK_HW]
    )


@njit(cache=True)
def trailer_box(
    veh: np.ndarray, ego: np.ndarray, b: int, p: np.ndarray
) -> tuple[float, float, float, float, float]:
    """Semitrailer box, about the kingpin on the tractor's rear axle."""
    return body_box(
        veh[b, 0, V_X], veh[b, 0, V_Y], ego[b, E_PSI2], p[P_TL_FRONT], p[P_TL_REAR], p[P_TRUCK_HW]
    )


@njit(cache=True)
def ego_extent(
    veh: np.ndarray, ego: np.ndarray, b: int, p: np.ndarray
) -> tuple[float, float, float, float]:
    """Ego's ``(rear_x, front_x, min_y, max_y)`` over both bodies [m]."""
    tx, ty, tpsi, thl, thw = tractor_box(veh, b, p)
    lx, ly, lpsi, lhl, lhw = trailer_box(veh, ego, b, p)
    t_rear, t_front = box_x_extent(tx, tpsi, thl, thw)
    l_rear, l_front = box_x_extent(lx, lpsi, lhl, lhw)
    t_lo, t_hi = box_y_extent(ty, tpsi, thl, thw)
    l_lo, l_hi = box_y_extent(ly, lpsi, lhl, lhw)
    return min(t_rear, l_rear), max(t_front, l_front), min(t_lo, l_lo), max(t_hi, l_hi)


@njit(cache=True)
def front_axle(veh: np.ndarray, b: int, p: np.ndarray) -> tuple[float, float]:
    """Position of the tractor's front axle [m]."""
    psi = veh[b, 0, V_PSI]
    return veh[b, 0, V_X] + p[P_L1] * math.cos(psi), veh[b, 0, V_Y] + p[P_L1] * math.sin(psi)


@njit(cache=True)
def lane_of(y: float, p: np.ndarray) -> int:
    """Index of the lane that holds lateral position ``y``, clipped to the road."""
    lane = math.floor(y / p[P_LANE_W] + 0.5)
    return min(max(lane, 0), int(p[P_NLANES]) - 1)


@njit(cache=True)
def overlaps_lane(lo: float, hi: float, lane: int, p: np.ndarray) -> bool:
    """Whether the lateral interval ``[lo, hi]`` reaches into lane ``lane``."""
    w = p[P_LANE_W]
    return hi > (lane - 0.5) * w and lo < (lane + 0.5) * w


@njit(cache=True)
def car_idm(v: float, v0: float, gap: float, dv: float, has_leader: bool, p: np.ndarray) -> float:
    """IDM acceleration with the packed parameters [m/s²]."""
    return idm_acceleration(
        v, v0, gap, dv, has_leader, p[P_D0], p[P_T], p[P_A], p[P_B], p[P_DELTA], p[P_AMIN]
    )


@njit(cache=True)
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


@njit(cache=True)
def ego_idm_towards(
    veh: np.ndarray, b: int, leader: int, ego_front: float, v0: float, p: np.ndarray
) -> float:
    """Ego IDM acceleration towards car ``leader`` (or the free road if -1) [m/s²]."""
    v = veh[b, 0, V_V]
    if leader < 0:
        return car_idm(v, v0, 0.0, 0.0, False, p)
    gap = veh[b, leader, V_X] - p[P_CAR_HL] - ego_front
    return car_idm(v, v0, gap, v - veh[b, leader, V_V], True, p)
