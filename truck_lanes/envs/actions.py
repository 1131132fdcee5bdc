"""The agents' action spaces (paper Table II) and their mapping onto simulator commands."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from truck_lanes.sim import BatchedSim
from truck_lanes.sim.validation import check_choice

AGENTS = ("agent1", "agent2")

ACTION_NAMES: dict[str, tuple[str, ...]] = {
    # Agent1: lane changes only; the speed comes from IDM.
    "agent1": ("stay", "left", "right"),
    # Agent2: accelerations held over the 1 s interval, or a lane change at constant speed.
    "agent2": ("keep", "brake2", "brake9", "accel2", "left", "right"),
}


class ActionTable(NamedTuple):
    """Simulator commands per discrete action: setpoint change, acceleration, IDM on/off."""

    lateral: np.ndarray
    """+1 left, -1 right, 0 stay."""
    accel: np.ndarray
    """Held acceleration [m/s²] where ``use_idm`` is false."""
    use_idm: np.ndarray


def action_table(agent: str) -> ActionTable:
    """The commands of each action of ``agent``.

    Raises:
        ParamError: an unknown agent, naming the allowed ones.
    """
    if agent == "agent1":
        return ActionTable(np.array([0, 1, -1]), np.zeros(3), np.ones(3, dtype=bool))
    if agent == "agent2":
        return ActionTable(
            np.array([0, 0, 0, 0, 1, -1]),
            np.array([0.0, -2.0, -9.0, 2.0, 0.0, 0.0]),
            np.zeros(6, dtype=bool),
        )
    check_choice("agent", agent, AGENTS)
    raise AssertionError("unreachable: every agent of AGENTS has a table above")


def action_index(action: object) -> int:
    """``action`` as an index if it is an integer (a Python or numpy one), else -1.

    A bool or a float is no action even where it equals one (``True == 1``, ``1.0 == 1``).
    """
    if isinstance(action, np.ndarray) and action.shape == ():
        action = action[()]
    if isinstance(action, int | np.integer) and not isinstance(action, bool):
        return int(action)
    return -1


def decide(
    sim: BatchedSim,
    rows: np.ndarray,
    lateral: np.ndarray,
    accel: np.ndarray,
    use_idm: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One decision for ``rows``: apply the commands, simulate the interval, check the end.

    The one decision step of the env and of the evaluation harness, so that an episode is the
    same in both. A row whose press left the road is advanced too: ``advance`` moves nothing
    once an episode is done, but it clears the row's near-collision flag, so a near collision
    of the previous decision is not charged again.

    Returns:
        ``(terminated, truncated)`` per row, as :func:`episode_end`.
    """
    sim.command(rows, lateral, accel, use_idm)
    sim.advance(rows)
    return episode_end(sim, rows)


def episode_end(sim: BatchedSim, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(terminated, truncated)`` per row, after a decision (:meth:`BatchedSim.episode_end`).

    A crash or driving off the road terminates. Reaching d_max, checked once per decision,
    or the scenario's time limit truncates (docs/environments.md, "Episode End").
    """
    return sim.episode_end(rows)
