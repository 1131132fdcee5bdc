"""Trained models as evaluation policies (the ``Policy`` protocol of docs/CONTRACTS.md).

:class:`SB3Policy` wraps a trained SB3 Q-learning model and acts greedily, one batched
forward of the Q-network per call (an ensemble: on the mean Q of its members).
:class:`UncertaintyPolicy` acts for an :class:`~truck_lanes.agents.ensemble.EnsembleDQN` by
the author's uncertainty rule (:func:`cv_rule`, docs/ensemble.md). :func:`load_policy` loads a
``.zip`` checkpoint written by :class:`~truck_lanes.agents.dqn.DoubleDQN`,
:class:`~truck_lanes.agents.ensemble.EnsembleDQN` (or stock SB3 DQN) and wraps it.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DQN

from truck_lanes.agents.dqn import DoubleDQN
from truck_lanes.agents.ensemble import EnsembleDQN
from truck_lanes.sim.validation import (
    MissingFileError,
    ParamError,
    UserError,
    check_choice,
    check_range,
)

AGENT_BY_N_ACTIONS = {3: "agent1", 4: "agent2", 6: "agent2"}
"""The action-space size identifies the agent (docs/environments.md): 4 is Agent2 at the
crossing, its longitudinal actions, the first four of Agent2's six."""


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
            raise UserError(f"model has {n_actions} actions; expected 3 (agent1), 4 or 6 (agent2)")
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
        if isinstance(self.model, DoubleDQN):
            q = self.model.q_values(x)  # an ensemble's: the mean over its members
        else:
            q_net = self.model.q_net
            q = q_net.q_net(q_net.features_extractor(x))
        return q.cpu().numpy()


def model_class(path: Path) -> type[DoubleDQN]:
    """The algorithm class a model zip was saved by: EnsembleDQN or DoubleDQN."""
    try:
        with zipfile.ZipFile(path) as zf:
            data = json.loads(zf.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return DoubleDQN  # its loader names what is wrong with the file
    return EnsembleDQN if isinstance(data, dict) and "n_members" in data else DoubleDQN


def load_policy(
    path: str | Path, device: str = "cpu", uncertainty: str | None = None, threshold: float = 0.02
) -> SB3Policy | UncertaintyPolicy:
    """Load a checkpoint as a greedy :class:`SB3Policy`.

    Args:
        path: a ``model_<steps>.zip``, ``best_model.zip`` or ``final_model.zip``.
        device: torch device for the network.
        uncertainty: for an ensemble, "mean" or "cv" (:class:`UncertaintyPolicy`); None =
            the greedy :class:`SB3Policy` (an ensemble's mean Q). Refused for other models.
        threshold: the cv rule's threshold.

    Returns:
        The policy, named after the file.

    Raises:
        MissingFileError: ``path`` does not exist (a ``FileNotFoundError``).
        UserError: ``path`` is not a readable SB3 DQN checkpoint.
    """
    p = Path(path)
    if not p.is_file():
        raise MissingFileError(f"policy checkpoint not found: {p}")
    if not zipfile.is_zipfile(p):
        raise UserError(f"policy checkpoint {p} is not an SB3 .zip file")
    try:
        model = model_class(p).load(p, device=device)
    except Exception as exc:  # SB3 raises many kinds; name the file in one clear error.
        raise UserError(f"could not load policy checkpoint {p}: {exc}") from exc
    name = p.parent.name + "/" + p.stem if p.parent.name else p.stem
    if uncertainty is not None:
        if not isinstance(model, EnsembleDQN):
            raise ParamError(
                f"uncertainty={uncertainty!r} needs an ensemble model (algo=ensemble); "
                f"{p} is a single network"
            )
        return UncertaintyPolicy(model, uncertainty, threshold, name=name)
    return SB3Policy(model, name=name)


UNCERTAINTY_RULES = ("mean", "cv")
"""``evaluate uncertainty=``: the highest mean Q, or the coefficient-of-variation rule."""


def cv_rule(q_members: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The author's rule (Hoel et al. 2020) on the members' Q-values of a batch.

    c_v(s, a) = std_k Q_k(s, a) / |mean_k Q_k(s, a)| (the population std over the K
    members). The action is the one of the highest mean Q whose c_v is at most
    ``threshold``; where no action is, the decision falls back.

    Args:
        q_members: (K, B, n_actions) Q-values.
        threshold: the largest c_v an action may have.

    Returns:
        ``(actions, fallback, cv)``: (B,) the chosen actions (the highest-mean action
        where the decision falls back), (B,) bool where no action passes, and (B, n_actions)
        the c_v of every action.
    """
    q = np.asarray(q_members, dtype=np.float64)
    mean = q.mean(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        cv = q.std(axis=0) / np.abs(mean)
    cv = np.where(np.isnan(cv), np.inf, cv)  # 0/0: no certainty to claim
    ranked_mean = np.where(cv <= threshold, mean, -np.inf)
    fallback = np.asarray(~np.isfinite(ranked_mean).any(axis=1))
    actions = np.where(fallback, mean.argmax(axis=1), ranked_mean.argmax(axis=1))
    return actions.astype(np.int64), fallback, cv


class UncertaintyPolicy:
    """An ensemble's policy with its uncertainty, for the evaluation harness and renders.

    ``rule="mean"``: the action of the highest mean Q over the members. ``rule="cv"``: the
    author's rule (:func:`cv_rule`); a decision with no action under ``threshold`` takes the
    fallback, staying in the lane at the IDM's speed
    (:func:`~truck_lanes.envs.safety.idm_fallback_actions`).

    Args:
        model: the ensemble.
        rule: "mean" or "cv".
        threshold: the largest c_v of an action the cv rule takes.
        name: a name for reports.

    Attributes:
        fallbacks: (rows,) fallbacks per simulator row, since the last new simulator.
        max_cv: (rows,) per row, the largest c_v of the highest-mean action.
        last_cv: (B,) c_v of the executed actions of the last call.
        last_fallback: (B,) whether each decision of the last call fell back.
    """

    def __init__(
        self,
        model: EnsembleDQN,
        rule: str = "mean",
        threshold: float = 0.02,
        name: str = "ensemble",
    ) -> None:
        check_choice("uncertainty", rule, UNCERTAINTY_RULES)
        check_range(threshold > 0, "threshold", "> 0", threshold)
        self.model = model
        self.rule = rule
        self.threshold = float(threshold)
        self.name = name if rule == "mean" else f"{name}+cv{threshold:g}"
        self.agent = AGENT_BY_N_ACTIONS[int(model.action_space.n)]  # type: ignore[attr-defined]
        self.fallbacks = np.zeros(0, dtype=np.int64)
        self.max_cv = np.zeros(0)
        self.last_cv = np.zeros(0)
        self.last_fallback = np.zeros(0, dtype=bool)
        self._sim: Any = None

    def act(self, obs: np.ndarray, sim: Any = None, rows: np.ndarray | None = None) -> np.ndarray:
        """Actions for a (B, 27) batch of ``rows`` of ``sim`` (the fallback needs both)."""
        q = self.model.member_q_values(np.asarray(obs, dtype=np.float32)).cpu().numpy()
        actions, fallback, cv = cv_rule(q, self.threshold)
        best = q.mean(axis=0).argmax(axis=1)
        if self.rule == "mean":
            actions, fallback = best.astype(np.int64), np.zeros_like(fallback)
        elif fallback.any():
            if sim is None or rows is None:
                raise ValueError("the cv rule's fallback needs the simulator and its rows")
            from truck_lanes.envs.safety import idm_fallback_actions

            actions = actions.copy()
            actions[fallback] = idm_fallback_actions(self.agent, sim, np.asarray(rows)[fallback])
        n = len(actions)
        self.last_cv = cv[np.arange(n), actions]
        self.last_fallback = fallback
        if sim is not None and rows is not None:
            if sim is not self._sim:
                self._sim = sim
                self.fallbacks = np.zeros(sim.batch_size, dtype=np.int64)
                self.max_cv = np.zeros(sim.batch_size)
            rows = np.asarray(rows)
            self.fallbacks[rows] += fallback
            self.max_cv[rows] = np.maximum(self.max_cv[rows], cv[np.arange(n), best])
        return actions
