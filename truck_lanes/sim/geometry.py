"""Collision geometry: oriented boxes and their overlap (separating-axis test)."""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def _project_radius(ux: float, uy: float, c: float, s: float, hl: float, hw: float) -> float:
    # Half-extent of a box (axes (c, s) and (-s, c)) projected on the unit axis (ux, uy).
    return hl * abs(c * ux + s * uy) + hw * abs(-s * ux + c * uy)


@njit(cache=True)
def boxes_overlap(
    x1: float,
    y1: float,
    psi1: float,
    hl1: float,
    hw1: float,
    x2: float,
    y2: float,
    psi2: float,
    hl2: float,
    hw2: float,
) -> bool:
    """Whether two oriented boxes (centre, heading, half length, half width) intersect.

    Touching boxes do not count as overlapping.
    """
    c1, s1 = math.cos(psi1), math.sin(psi1)
    c2, s2 = math.cos(psi2), math.sin(psi2)
    dx, dy = x2 - x1, y2 - y1
    axes = ((c1, s1), (-s1, c1), (c2, s2), (-s2, c2))
    for ux, uy in axes:
        dist = abs(dx * ux + dy * uy)
        r = _project_radius(ux, uy, c1, s1, hl1, hw1) + _project_radius(ux, uy, c2, s2, hl2, hw2)
        if dist >= r:
            return False
    return True


@njit(cache=True)
def box_y_extent(y: float, psi: float, hl: float, hw: float) -> tuple[float, float]:
    """Lowest and highest lateral coordinate of an oriented box centred at lateral ``y``."""
    r = hl * abs(math.sin(psi)) + hw * abs(math.cos(psi))
    return y - r, y + r


@njit(cache=True)
def box_x_extent(x: float, psi: float, hl: float, hw: float) -> tuple[float, float]:
    """Rearmost and foremost longitudinal coordinate of an oriented box centred at ``x``."""
    r = hl * abs(math.cos(psi)) + hw * abs(math.sin(psi))
    return x - r, x + r
