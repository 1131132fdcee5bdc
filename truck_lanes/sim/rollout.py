"""Rollouts of candidate decision sequences on copies of the simulation state.

The lookahead planner (docs/baselines.md) scores each candidate by simulating it with the
very kernels that run the episodes, :func:`~truck_lanes.sim.core.command` and
:func:`~truck_lanes.sim.core.advance`; this module only drives them over a horizon.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from truck_lanes.sim.core import advance, command
from truck_lanes.sim.layout import E_LC, E_SET
from truck_lanes.sim.shield import check_headway, return_right


@njit(cache=True)
def rollout(
    veh: np.ndarray,
    ego: np.ndarray,
    starts: np.ndarray,
    speeds: np.ndarray,
    rows: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    first_lateral: np.ndarray,
    first_accel: np.ndarray,
    first_idm: np.ndarray,
    brisk: np.ndarray,
    clear_ahead: np.ndarray,
    steps: int,
    oncoming_lane: int,
    exposed: np.ndarray,
) -> None:
    """Simulate candidate ``k`` on copy ``veh[k], ego[k]`` for ``steps`` decisions.

    Decision 0 applies the first command of candidate ``k``. Every later one drives on the
    IDM, or, where ``brisk[k]``, at +2 m/s² while the IDM would not brake; in the oncoming
    lane it changes back once :func:`~truck_lanes.sim.shield.return_right` allows it with
    ``clear_ahead[k]``. ``exposed[k, r]`` counts the decisions of row ``rows[r]`` that end
    with the setpoint in ``oncoming_lane``.
    """
    n = rows.shape[0]
    lateral = np.zeros(n, dtype=np.int64)
    accel = np.zeros(n)
    use_idm = np.zeros(n, dtype=np.bool_)
    back = np.zeros(n, dtype=np.int64)
    verdict = np.zeros(n, dtype=np.int64)
    acc_idm = np.zeros(n)
    zeros = np.zeros(n)
    for k in range(veh.shape[0]):
        vk, ek = veh[k], ego[k]
        for t in range(steps):
            if t == 0:
                lateral[:] = first_lateral[k]
                accel[:] = first_accel[k]
                use_idm[:] = first_idm[k]
            else:
                return_right(vk, ek, rows, p, q, clear_ahead[k], back)
                for r in range(n):
                    lateral[r] = back[r] if ek[rows[r], E_LC] == 0.0 else 0
                    use_idm[r] = True
                    accel[r] = 0.0
                if brisk[k]:
                    check_headway(vk, ek, rows, lateral, zeros, p, q, verdict, acc_idm)
                    for r in range(n):
                        if acc_idm[r] > 0.0:
                            use_idm[r] = False
                            accel[r] = 2.0
            command(ek, rows, lateral, accel, use_idm, p)
            advance(vk, ek, starts, speeds, rows, p)
            for r in range(n):
                if ek[rows[r], E_SET] == oncoming_lane:
                    exposed[k, r] += 1.0
