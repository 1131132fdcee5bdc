"""Position-indexed desired-speed trajectories of the surrounding cars.

See docs/simulator.md, "Desired-speed trajectories".

A trajectory is piecewise constant over the distance a car travels, with a new uniform draw
from its class range every U(50, 250) m and each step applied as a linear ramp over 20 m.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from truck_lanes.sim.params import TrafficParams


def n_segments(traffic: TrafficParams, coverage: float) -> int:
    """Segments needed so that a trajectory covers ``coverage`` metres in the worst case."""
    return math.ceil(coverage / traffic.segment_range[0]) + 1


def draw_trajectory(
    rng: np.random.Generator,
    traffic: TrafficParams,
    speed_range: tuple[float, float],
    start: float,
    n: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw one trajectory starting at travel position ``start``.

    Returns:
        ``(starts, speeds)``: the travel position where each segment begins [m] and its
        desired speed [m/s], both of length ``n``.
    """
    lengths = rng.uniform(traffic.segment_range[0], traffic.segment_range[1], size=n)
    speeds = rng.uniform(speed_range[0], speed_range[1], size=n)
    starts = np.empty(n)
    starts[0] = start
    starts[1:] = start + np.cumsum(lengths[:-1])
    return starts, speeds


@njit(cache=True)
def trajectory_speed(
    starts: np.ndarray, speeds: np.ndarray, pos: float, ptr: int, ramp: float
) -> tuple[float, int]:
    """Desired speed at travel position ``pos``.

    Args:
        starts: Segment start positions, ascending [m].
        speeds: Segment speeds [m/s].
        pos: Travel position of the car [m].
        ptr: Segment index found last time; cars never reverse, so the search moves forward.
        ramp: Length of the linear ramp at a segment start [m].

    Returns:
        The desired speed [m/s] and the updated segment index.
    """
    n = starts.shape[0]
    while ptr + 1 < n and starts[ptr + 1] <= pos:
        ptr += 1
    into = pos - starts[ptr]
    if ptr > 0 and into < ramp:
        prev = speeds[ptr - 1]
        return prev + (speeds[ptr] - prev) * (into / ramp), ptr
    return speeds[ptr], ptr
