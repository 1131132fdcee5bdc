"""Intelligent Driver Model (Treiber, Hennecke & Helbing 2000).

Scalar, numba-compiled; called from the batched kernels in :mod:`truck_lanes.sim.core`.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def idm_acceleration(
    v: float,
    v0: float,
    gap: float,
    dv: float,
    has_leader: bool,
    d0: float,
    T: float,
    a: float,
    b: float,
    delta: float,
    a_min: float,
) -> float:
    """IDM acceleration, clipped to ``[a_min, a]`` [m/s²].

    Args:
        v: Speed of the follower [m/s].
        v0: Desired speed [m/s].
        gap: Leader's rear bumper minus follower's front bumper [m].
        dv: Approach rate ``v - v_leader`` [m/s].
        has_leader: Whether there is a leader; if not, only the free-road term acts.
        d0: Jam distance [m].
        T: Time headway [s].
        a: Maximal acceleration [m/s²].
        b: Comfortable deceleration [m/s²].
        delta: Acceleration exponent [-].
        a_min: Physical braking limit (negative) [m/s²].
    """
    if v0 > 0.0:
        free = 1.0 - (v / v0) ** delta
    else:
        free = -1e9
    if has_leader:
        if gap <= 0.0:
            # Overlapping bodies: full brake, whatever the free-road term says
            # (docs/simulator.md, "Longitudinal model: IDM").
            return a_min
        s_star = d0 + max(0.0, v * T + v * dv / (2.0 * math.sqrt(a * b)))
        acc = a * (free - (s_star / gap) ** 2)
    else:
        acc = a * free
    if acc < a_min:
        return a_min
    if acc > a:
        return a
    return acc
