"""MOBIL lane-change decisions (Kesting, Treiber & Helbing 2007) for the ego.

Decides at the decision rate, and only while no lane change is in progress (docs/simulator.md,
"MOBIL"). The accelerations are IDM predictions for the ego (a_e), the new follower (a_n) and
the old follower (a_o), before (plain) and after (tilde) the change.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from truck_lanes.sim.layout import (
    E_LC,
    E_SET,
    P_ATH,
    P_BSAFE,
    P_CAR_HL,
    P_NLANES,
    P_POLITE,
    P_VMAX,
    V_ACTIVE,
    V_DIR,
    V_LANE,
    V_V,
    V_V0,
    V_X,
    ego_extent,
)
from truck_lanes.sim.leaders import car_idm, ego_idm_towards, neighbour_in_lane


@njit(cache=True)
def _follower_acc(
    veh: np.ndarray,
    b: int,
    f: int,
    leader_rear: float,
    leader_v: float,
    has_leader: bool,
    p: np.ndarray,
) -> float:
    v = veh[b, f, V_V]
    gap = leader_rear - (veh[b, f, V_X] + p[P_CAR_HL])
    return car_idm(v, veh[b, f, V_V0], gap, v - leader_v, has_leader, p)


@njit(cache=True)
def _car_leader_in_lane(veh: np.ndarray, b: int, f: int, lane: int) -> int:
    # Nearest car ahead of follower f in `lane`, the ego left out.
    return neighbour_in_lane(veh, b, lane, veh[b, f, V_X], True, f)


@njit(cache=True)
def mobil_gain(
    veh: np.ndarray, ego: np.ndarray, b: int, target: int, p: np.ndarray
) -> tuple[bool, float]:
    """Safety and incentive of a change of the ego into lane ``target``.

    Returns:
        ``(safe, gain)``: whether the new follower's braking stays above ``-b_safe`` and the
        gaps stay positive, and the MOBIL acceleration gain [m/s²].
    """
    current = int(ego[b, E_SET])
    rear, front, _, _ = ego_extent(veh, ego, b, p)
    centre = 0.5 * (rear + front)
    v_e = veh[b, 0, V_V]
    v0 = p[P_VMAX]
    pol = p[P_POLITE]

    lead_now = neighbour_in_lane(veh, b, current, centre, True, -1)
    lead_new = neighbour_in_lane(veh, b, target, centre, True, -1)
    a_e = ego_idm_towards(veh, b, lead_now, front, v0, p)
    if lead_new >= 0 and veh[b, lead_new, V_X] - p[P_CAR_HL] - front <= 0.0:
        return False, -1e9
    a_e_new = ego_idm_towards(veh, b, lead_new, front, v0, p)

    # New follower: after the change its leader is the ego.
    n = neighbour_in_lane(veh, b, target, centre, False, -1)
    a_n = 0.0
    a_n_new = 0.0
    if n >= 0:
        if rear - (veh[b, n, V_X] + p[P_CAR_HL]) <= 0.0:
            return False, -1e9
        a_n_new = _follower_acc(veh, b, n, rear, v_e, True, p)
        if a_n_new <= -p[P_BSAFE]:
            return False, -1e9
        if pol != 0.0:
            ln = _car_leader_in_lane(veh, b, n, target)
            a_n = _follower_acc(
                veh,
                b,
                n,
                veh[b, ln, V_X] - p[P_CAR_HL] if ln >= 0 else 0.0,
                veh[b, ln, V_V] if ln >= 0 else 0.0,
                ln >= 0,
                p,
            )

    # Old follower: loses the ego as its leader.
    a_o = 0.0
    a_o_new = 0.0
    if pol != 0.0:
        o = neighbour_in_lane(veh, b, current, centre, False, -1)
        if o >= 0:
            a_o = _follower_acc(veh, b, o, rear, v_e, True, p)
            a_o_new = _follower_acc(
                veh,
                b,
                o,
                veh[b, lead_now, V_X] - p[P_CAR_HL] if lead_now >= 0 else 0.0,
                veh[b, lead_now, V_V] if lead_now >= 0 else 0.0,
                lead_now >= 0,
                p,
            )
    gain = a_e_new - a_e + pol * ((a_n_new - a_n) + (a_o_new - a_o))
    return True, gain


@njit(cache=True)
def mobil_decide(
    veh: np.ndarray, ego: np.ndarray, rows: np.ndarray, p: np.ndarray, out: np.ndarray
) -> None:
    """MOBIL's lateral command per row: +1 left, -1 right, 0 stay (written to ``out``)."""
    n_lanes = int(p[P_NLANES])
    for k in range(rows.shape[0]):
        b = rows[k]
        out[k] = 0
        if ego[b, E_LC] != 0.0:
            continue
        current = int(ego[b, E_SET])
        best, best_gain = 0, p[P_ATH]
        for side in (1, -1):
            target = current + side
            if target < 0 or target >= n_lanes:
                continue
            # Only lanes that carry the ego's direction of travel are candidates.
            has_oncoming = False
            for j in range(1, veh.shape[1]):
                if (
                    veh[b, j, V_ACTIVE] != 0.0
                    and veh[b, j, V_DIR] < 0.0
                    and int(veh[b, j, V_LANE]) == target
                ):
                    has_oncoming = True
            if has_oncoming:
                continue
            safe, gain = mobil_gain(veh, ego, b, target, p)
            if safe and gain > best_gain:
                best, best_gain = side, gain
        out[k] = best
