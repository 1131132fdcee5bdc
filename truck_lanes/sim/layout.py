"""Array layout of the batched simulation state, and the geometry helpers on it.

The state of ``B`` episodes with ``N`` vehicle slots each lives in two float64 arrays so that
one compiled kernel call advances all of them:

- ``veh[B, N, V_COLS]``: one row per vehicle; slot 0 is the ego. For a car the reference point
  is its centre; for the ego it is the tractor's rear axle (the kingpin).
- ``ego[B, E_COLS]``: ego-only and episode-level state.

Parameters are packed once into a float64 vector ``p`` (indices ``P_*``). The observation's
layout (``OBS_*``) lives here too. The driver models' searches over this state (leaders,
followers) are in :mod:`truck_lanes.sim.leaders`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numba import njit

from truck_lanes.sim.geometry import box_x_extent, box_y_extent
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

# Packed parameters: each index is declared once, with the value it packs, so the order,
# the count and pack_params cannot drift apart.
_PACKED: list[Callable[[SimParams], float]] = []


def _packed(value: Callable[[SimParams], float]) -> int:
    """Reserve the next index of the packed vector for ``value(params)``."""
    _PACKED.append(value)
    return len(_PACKED) - 1


P_D0 = _packed(lambda s: s.idm.d0)
P_T = _packed(lambda s: s.idm.T)
P_A = _packed(lambda s: s.idm.a)
P_B = _packed(lambda s: s.idm.b)
P_DELTA = _packed(lambda s: s.idm.delta)
P_AMIN = _packed(lambda s: s.idm.a_min)
P_VMAX = _packed(lambda s: s.scenario.ego_max_speed)
P_LANE_W = _packed(lambda s: s.scenario.lane_width)
P_NLANES = _packed(lambda s: s.scenario.n_lanes)
P_L1 = _packed(lambda s: s.truck.wheelbase)
P_L2 = _packed(lambda s: s.truck.trailer_wheelbase)
P_TR_FRONT = _packed(lambda s: s.truck.wheelbase + s.truck.front_overhang)
P_TR_REAR = _packed(lambda s: s.truck.rear_overhang)
P_TL_FRONT = _packed(lambda s: s.truck.trailer_front)
P_TL_REAR = _packed(lambda s: s.truck.trailer_rear)
P_TRUCK_HW = _packed(lambda s: s.truck.width / 2)
P_CAR_HL = _packed(lambda s: s.car.length / 2)
P_CAR_HW = _packed(lambda s: s.car.width / 2)
P_KF = _packed(lambda s: s.lateral.k_far)
P_KN = _packed(lambda s: s.lateral.k_near)
P_KI = _packed(lambda s: s.lateral.k_int_ref)
P_KI_EXP = _packed(lambda s: s.lateral.k_int_exponent)
P_KI_VREF = _packed(lambda s: s.lateral.v_ref)
P_KI_VMIN = _packed(lambda s: s.lateral.v_sched_min)
P_NEAR_PT = _packed(lambda s: s.lateral.near_distance)
P_FAR_T = _packed(lambda s: s.lateral.far_time)
P_FAR_MIN = _packed(lambda s: s.lateral.far_min)
P_MAX_STEER = _packed(lambda s: s.lateral.max_steer)
P_MAX_RATE = _packed(lambda s: s.lateral.max_steer_rate)
P_DONE_LAT = _packed(lambda s: s.lateral.done_lateral_error)
P_DONE_HEAD = _packed(lambda s: s.lateral.done_heading_error)
P_DT = _packed(lambda s: s.dt)
P_NSUB = _packed(lambda s: s.substeps)
P_NEAR_COLL = _packed(lambda s: s.near_distance)
P_RAMP = _packed(lambda s: s.traffic.ramp_length)
P_POLITE = _packed(lambda s: s.mobil.politeness)
P_ATH = _packed(lambda s: s.mobil.a_th)
P_BSAFE = _packed(lambda s: s.mobil.b_safe)
P_OBS_DS = _packed(lambda s: s.obs_range)
P_OBS_DV = _packed(lambda s: s.obs_speed)
P_DMAX = _packed(lambda s: s.scenario.d_max)
# The time limit, less a rounding margin: a run of dt steps reaches it without overshooting.
P_TIME_LIMIT = _packed(lambda s: s.scenario.max_duration - 1e-9)
P_OBS_SETPOINT = _packed(lambda s: 1.0 if s.obs_lane_flags == "setpoint" else 0.0)
P_COLS = len(_PACKED)


def pack_params(params: SimParams) -> np.ndarray:
    """Pack the parameters the kernels need into one float64 vector (indices ``P_*``)."""
    return np.array([value(params) for value in _PACKED], dtype=np.float64)


# Observation layout: the ego's inputs s1..s3, then one slot of three per vehicle, nearest
# first (docs/environments.md, "Observation"). The observe kernel writes it; the env's Box
# and the CNN's slices read it from here.
OBS_EGO = 3
"""Ego inputs at the start of the observation: speed, lane left, lane right."""
OBS_VEHICLES = 8
"""Vehicle slots of the observation."""
OBS_PER_VEHICLE = 3
"""Inputs per vehicle slot: Δs, Δv, lane offset."""
OBS_SIZE = OBS_EGO + OBS_VEHICLES * OBS_PER_VEHICLE
O_SPEED, O_LEFT, O_RIGHT = range(OBS_EGO)
"""Indices of the ego inputs."""
O_DS, O_DV, O_OFFSET = range(OBS_PER_VEHICLE)
"""Offsets of the inputs within a vehicle slot."""
OBS_EGO_BOUNDS = ((0.0, 1.0), (0.0, 1.0), (0.0, 1.0))
"""(low, high) of each ego input: speed / v_max, and the two lane flags."""
OBS_VEHICLE_BOUNDS = ((-1.0, 1.0), (-2.0, 2.0), (-1.0, 1.0))
"""(low, high) of each vehicle input: clipped Δs / Δs_max, Δv / v_max (oncoming cars reach
-2), lane offset clipped to ±1."""


@njit(cache=True, inline="always")
def obs_slot(i: int) -> int:
    """Index of the first input (Δs) of vehicle slot ``i``."""
    return OBS_EGO + OBS_PER_VEHICLE * i


def obs_bounds() -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of every observation entry, float32."""
    bounds = np.array(OBS_EGO_BOUNDS + OBS_VEHICLE_BOUNDS * OBS_VEHICLES, dtype=np.float32)
    return bounds[:, 0].copy(), bounds[:, 1].copy()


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
