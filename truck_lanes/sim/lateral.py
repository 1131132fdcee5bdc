"""Two-point visual steering control (Salvucci & Gray 2004) for the ego's lane keeping.

The steering rate is ``k_f·dθ_far/dt + k_n·dθ_near/dt + k_I·θ_near``. The angle rates are
taken on the measurement (the vehicle's own motion), not on the setpoint, so a setpoint
change gives no derivative kick and the result does not depend on the integration step.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def integral_gain(v: float, k_ref: float, exponent: float, v_ref: float, v_min: float) -> float:
    """Speed-scheduled near-point gain ``k_ref·(v/v_ref)^exponent`` [1/s]."""
    return k_ref * (max(v, v_min) / v_ref) ** exponent


@njit(cache=True)
def two_point_steer_rate(
    y_front: float,
    psi: float,
    v: float,
    steer: float,
    y_set: float,
    wheelbase: float,
    k_far: float,
    k_near: float,
    k_int: float,
    near_distance: float,
    far_distance: float,
) -> float:
    """Unclipped steering rate of the two-point controller [rad/s].

    Args:
        y_front: Lateral position of the front axle [m].
        psi: Heading of the steered body [rad].
        v: Rear-axle speed [m/s].
        steer: Current steering angle [rad].
        y_set: Lateral position of the setpoint lane's centreline [m].
        wheelbase: Wheelbase of the steered body [m].
        k_far: Far-point rate gain [-].
        k_near: Near-point rate gain [-].
        k_int: Near-point angle gain [1/s].
        near_distance: Near point ahead of the front axle [m].
        far_distance: Far point ahead of the front axle [m].
    """
    e = y_set - y_front
    theta_near = math.atan2(e, near_distance) - psi
    psi_dot = v / wheelbase * math.tan(steer)
    # Front-axle lateral speed: rear-axle motion plus rotation about the rear axle.
    e_dot = -(v * math.sin(psi) + wheelbase * math.cos(psi) * psi_dot)
    near_dot = near_distance * e_dot / (near_distance**2 + e * e) - psi_dot
    far_dot = far_distance * e_dot / (far_distance**2 + e * e) - psi_dot
    return k_far * far_dot + k_near * near_dot + k_int * theta_near
