"""Kinematic vehicle models: the bicycle model (cars) and the tractor–semitrailer (ego).

Both take the speed of the (tractor) rear axle and a steering angle and advance one
integration step. The semitrailer's kingpin sits on the tractor's rear axle
(docs/simulator.md, "Vehicles and geometry").
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def bicycle_step(
    x: float, y: float, psi: float, v: float, steer: float, wheelbase: float, dt: float
) -> tuple[float, float, float]:
    """Advance a kinematic bicycle (reference point: rear axle) by ``dt``.

    Returns:
        ``(x, y, psi)`` after the step [m, m, rad].
    """
    psi_new = psi + v / wheelbase * math.tan(steer) * dt
    mid = 0.5 * (psi + psi_new)
    return x + v * math.cos(mid) * dt, y + v * math.sin(mid) * dt, psi_new


@njit(cache=True)
def semitrailer_step(
    x: float,
    y: float,
    psi1: float,
    psi2: float,
    v: float,
    steer: float,
    wheelbase: float,
    trailer_wheelbase: float,
    dt: float,
) -> tuple[float, float, float, float]:
    """Advance a kinematic tractor–semitrailer by ``dt``.

    The tractor is a bicycle about its rear axle; the trailer's heading relaxes towards the
    tractor's, ``dψ2/dt = v / L2 · sin(ψ1 − ψ2)``, for a hitch on the rear axle.

    Returns:
        ``(x, y, psi1, psi2)`` of the tractor rear axle and both headings after the step.
    """
    x_new, y_new, psi1_new = bicycle_step(x, y, psi1, v, steer, wheelbase, dt)
    mid = 0.5 * (psi1 + psi1_new)
    psi2_new = psi2 + v / trailer_wheelbase * math.sin(mid - psi2) * dt
    return x_new, y_new, psi1_new, psi2_new
