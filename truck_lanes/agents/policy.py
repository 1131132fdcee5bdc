"""Trained models as evaluation policies (the ``Policy`` protocol of docs/CONTRACTS.md).

:class:`SB3Policy` wraps a trained SB3 Q-learning model and acts greedily, one batched
forward of the Q-network per call. :func:`load_policy` loads a ``.zip`` checkpoint written by
:class:`~truck_lanes.agents.dqn.DoubleDQN` (or stock SB3 DQN) and wraps it.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN

from truck_lanes.agents.dqn import DoubleDQN

AGENT_BY_N_ACTIONS = {3: "agent1", 6: "agent2"}
"""The action-space size identifies the agent (docs/environments.md)."""


class SB3Policy:
    """Greedy policy of an SB3 DQN-family model, batched.

    Args:
        model: a trained :class:`~stable_baselines3.DQN` (DoubleDQN included).
        name: a name for reports; default ``"dqn"``.

    Attributes:
        name: the policy's name.
        agent: "agent1" (3 actions) or "agent2" (6 actions).
    """

    def __init__(self, model: DQN, name: str = "dqn") -> None:
        n_actions = int(model.action_space.n)  # type: ignore[attr-defined]
        if n_actions not in AGENT_BY_N_ACTIONS:
            raise ValueError(f"model has {n_actions} actions; expected 3 (agent1) or 6 (agent2)")
        self.model = model
        self.name = name
        self.agent = AGENT_BY_N_ACTIONS[n_actions]
        self._device = model.device

    @th.no_grad()
    def act(self, obs: np.ndarray, sim: Any = None, rows: np.ndarray | None = None) -> np.ndarray:
        """Greedy actions for a batch.

        Args:
            obs: (B, 27) float32 observations.
            sim: the batched simulator (unused: the policy sees only the observation).
            rows: the sim rows of ``obs`` (unused).

        Returns:
            (B,) int64 actions.
        """
        return self.q_values(obs).argmax(axis=1).astype(np.int64)

    @th.no_grad()
    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """The online network's Q-values, ``(B, n_actions)``, for (B, 27) observations.

        The safety layer's shield reads them to execute the highest-Q safe action.
        """
        x = th.as_tensor(np.asarray(obs, dtype=np.float32), device=self._device)
        if x.dim() == 1:
            x = x.unsqueeze(0)
        q_net = self.model.q_net
        return q_net.q_net(q_net.features_extractor(x)).cpu().numpy()


def load_policy(path: str | Path, device: str = "cpu") -> SB3Policy:
    """Load a checkpoint as a greedy :class:`SB3Policy`.

    Args:
        path: a ``model_<steps>.zip``, ``best_model.zip`` or ``final_model.zip``.
        device: torch device for the network.

    Returns:
        The policy, named after the file.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: ``path`` is not a readable SB3 DQN checkpoint.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"policy checkpoint not found: {p}")
    if not zipfile.is_zipfile(p):
        raise ValueError(f"policy checkpoint {p} is not an SB3 .zip file")
    try:
        model = DoubleDQN.load(p, device=device)
    except Exception as exc:  # SB3 raises many kinds; name the file in one clear error.
        raise ValueError(f"could not load policy checkpoint {p}: {exc}") from exc
    name = p.parent.name + "/" + p.stem if p.parent.name else p.stem
    return SB3Policy(model, name=name)
