"""Hand-built traffic scenes for the physics and semantics tests."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from truck_lanes.sim import BatchedSim, Scenario, SimParams
from truck_lanes.sim.layout import E_SET, P_NSUB


def scene(
    cars: Sequence[tuple[float, int, float]] = (),
    *,
    ego_lane: int = 1,
    ego_speed: float = 25.0,
    directions: Sequence[float] | None = None,
    desired: Sequence[float] | None = None,
) -> Scenario:
    """A scenario with the ego centre at x = 0 and cars ``(centre x, lane, speed)``.

    Each car's desired speed is constant: ``desired[j]``, or its initial speed.
    """
    n = len(cars)
    x = np.array([c[0] for c in cars], dtype=float)
    v = np.array([c[2] for c in cars], dtype=float)
    want = np.array(desired if desired is not None else v, dtype=float)
    return Scenario(
        ego_x=0.0,
        ego_lane=ego_lane,
        ego_speed=ego_speed,
        car_x=x,
        car_lane=np.array([c[1] for c in cars], dtype=np.int64),
        car_dir=np.array(directions if directions is not None else np.ones(n), dtype=float),
        car_speed=v,
        traj_starts=np.full((n, 1), -1e9),
        traj_speeds=want[:, None],
    )


def sim_with(sc: Scenario, params: SimParams | None = None, n_slots: int = 8) -> BatchedSim:
    """A batch-of-one sim holding ``sc``; unused slots stay empty."""
    params = params or SimParams()
    params = params.replace(scenario={"n_cars": max(n_slots, 1)})
    sim = BatchedSim(params, 1)
    sim.load(0, sc)
    return sim


ROWS = np.zeros(1, dtype=np.int64)


def decide(sim: BatchedSim, lateral: int = 0, accel: float | None = None) -> None:
    """One decision: a setpoint change and IDM (``accel=None``) or a held acceleration."""
    sim.command(ROWS, np.array([lateral]), np.array([accel or 0.0]), np.array([accel is None]))


def fine_steps(sim: BatchedSim, seconds: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Advance integration step by integration step, recording ``(veh, ego)`` copies."""
    from truck_lanes.sim.core import advance

    p = sim.p.copy()
    p[P_NSUB] = 1
    out = []
    for _ in range(round(seconds / sim.params.dt)):
        advance(sim.veh, sim.ego, sim.starts, sim.speeds, ROWS, p)
        out.append((sim.veh[0].copy(), sim.ego[0].copy()))
    return out


def setpoint(sim: BatchedSim) -> int:
    """The ego's setpoint lane."""
    return int(sim.ego[0, E_SET])
