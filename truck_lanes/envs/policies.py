"""Scripted policies that drive the env through the agents' own action spaces.

A policy sees a batch of observations plus the simulator rows they came from; the reference
driver reads the simulator state (MOBIL needs the neighbours' accelerations), the learned
agents only the observation. All of them act through :func:`~truck_lanes.envs.actions
.action_table`, the code path an agent takes.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from truck_lanes.envs.actions import ACTION_NAMES, AGENTS
from truck_lanes.sim.core import BatchedSim
from truck_lanes.sim.validation import ParamError, check_choice

SCRIPTED = ("reference", "stay", "random", "scripted")


@runtime_checkable
class Policy(Protocol):
    """What the evaluation harness and the CLIs drive: a batched action function."""

    name: str
    """Shown in tables and file names."""
    agent: str
    """The action space it acts in: ``"agent1"`` or ``"agent2"``."""

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """Actions for ``obs`` of shape ``(B, 27)``, which belong to ``rows`` of ``sim``."""
        ...


class ReferencePolicy:
    """IDM + MOBIL (docs/simulator.md, "MOBIL") as Agent1 actions; IDM alone without lane changes.

    Args:
        lane_changes: ``False`` gives the overtaking case's IDM-only reference.
    """

    agent = "agent1"

    def __init__(self, lane_changes: bool = True) -> None:
        self.lane_changes = lane_changes
        self.name = "reference" if lane_changes else "reference-idm"

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """MOBIL's choice per row: 0 stay, 1 left, 2 right."""
        if not self.lane_changes:
            return np.zeros(len(rows), dtype=np.int64)
        lateral = sim.mobil(rows)
        # Agent1 actions: +1 (left) -> 1, -1 (right) -> 2.
        return np.where(lateral > 0, 1, np.where(lateral < 0, 2, 0))


class StayPolicy:
    """Always Agent1's a1: stay in the lane, speed from IDM."""

    name = "stay"
    agent = "agent1"

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """Action 0 for every row."""
        return np.zeros(len(rows), dtype=np.int64)


class RandomPolicy:
    """Uniformly random actions of ``agent``, from its own seeded generator.

    Args:
        agent: ``"agent1"`` or ``"agent2"``.
        seed: Seed of the policy's generator.
        n_actions: Draw among the first ``n_actions`` actions only; None: all of them.
    """

    def __init__(self, agent: str = "agent2", seed: int = 0, n_actions: int | None = None) -> None:
        check_choice("agent", agent, AGENTS)
        self.agent = agent
        self.name = f"random-{agent}"
        self._n = n_actions or len(ACTION_NAMES[agent])
        self._rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, sim: BatchedSim, rows: np.ndarray) -> np.ndarray:
        """A uniform draw per row."""
        return self._rng.integers(0, self._n, size=len(rows))


def reference_for(scenario: str) -> Policy:
    """The paper's reference of a scenario.

    IDM+MOBIL on the highway, IDM when overtaking, and at the crossing IDM with the HCM's
    gap acceptance (:class:`~truck_lanes.envs.crossing_policies.GapAcceptanceDriver`).
    """
    if scenario == "crossing":
        from truck_lanes.envs.crossing_policies import GapAcceptanceDriver

        return GapAcceptanceDriver()
    return ReferencePolicy(lane_changes=scenario == "highway")


def make_policy(
    name: str, scenario: str = "highway", agent: str | None = None, seed: int = 0
) -> Policy:
    """A scripted policy by name: ``reference``, ``stay``, ``random`` or ``scripted``.

    ``scripted`` is the observation-only rule of docs/baselines.md (``agent``, default
    agent2) or, at the crossing, :class:`~truck_lanes.envs.crossing_policies
    .CrossingScriptedDriver`.

    At the crossing ``stay`` is :class:`~truck_lanes.envs.crossing_policies.EmptyRoadDriver`
    (wait for an empty road), and ``random`` draws among its four actions.

    Raises:
        ParamError: an unknown name, naming the allowed ones.
    """
    if name == "reference":
        return reference_for(scenario)
    if name == "stay":
        if scenario == "crossing":
            from truck_lanes.envs.crossing_policies import EmptyRoadDriver

            return EmptyRoadDriver()
        return StayPolicy()
    if name == "scripted":
        if scenario == "crossing":
            from truck_lanes.envs.crossing_policies import CrossingScriptedDriver

            return CrossingScriptedDriver()
        from truck_lanes.envs.baselines import ScriptedDriver

        return ScriptedDriver(agent or "agent2")
    if name == "random":
        # At the crossing: Agent2's first four actions, the crossing's own.
        return RandomPolicy(agent or "agent2", seed, 4 if scenario == "crossing" else None)
    raise ParamError(
        f"policy={name!r} is not allowed: choose one of {', '.join(SCRIPTED)} "
        "or a path to a trained model (.zip)"
    )
