"""Replay memory with the paper's rule for the end of a successful episode (docs/training.md).

The paper (§II-C.3): "at the end of a successful episode, the future discounted return was 0.
To avoid that the agent learned this, the last experience e_end was not stored in the
experience replay memory." Collision and off-road transitions end the episode with
``terminated=True`` and are stored with ``done = 1``.

:class:`PaperReplayBuffer` is a :class:`stable_baselines3.common.buffers.ReplayBuffer` with a
switch ``drop_last_transition``:

* ``True`` (the paper): a transition whose ``info["TimeLimit.truncated"]`` is true (SB3's
  VecEnv sets it from gymnasium's ``truncated and not terminated``) is not stored.
* ``False``: everything is stored, and SB3's ordinary time-limit handling applies
  (``handle_timeout_termination=True`` bootstraps truncated transitions).

The storage is SB3's numpy arrays, so pickling and ``DQN.save_replay_buffer`` /
``load_replay_buffer`` work unchanged. Sampling goes through torch views of the same memory
(``torch.from_numpy`` shares it), with one ``index_select`` per field instead of numpy fancy
indexing plus five tensor copies: the same uniform sampling, with less per-call overhead.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize


class TensorBatch(NamedTuple):
    """A mini-batch as plain tensors, the lean counterpart of ``ReplayBufferSamples``."""

    observations: th.Tensor
    """(B, obs_dim) float32."""
    actions: th.Tensor
    """(B, 1) int64."""
    next_observations: th.Tensor
    """(B, obs_dim) float32."""
    dones: th.Tensor
    """(B, 1) float32: 1 for a terminal transition (not for a bootstrapped time-out)."""
    rewards: th.Tensor
    """(B, 1) float32."""


_VIEW_NAMES = ("_obs_t", "_next_obs_t", "_actions_t", "_rewards_t", "_terminals_t")


class PaperReplayBuffer(ReplayBuffer):
    """SB3 replay buffer that can leave out the last transition of a successful episode.

    Args:
        buffer_size: capacity in transitions (paper: 500,000).
        observation_space: the env's observation space (a flat Box).
        action_space: the env's action space (Discrete).
        device: torch device of the sampled tensors.
        n_envs: number of parallel envs; ``drop_last_transition`` needs 1.
        optimize_memory_usage: not supported (it shares obs and next_obs slots).
        handle_timeout_termination: SB3's bootstrapping of truncated transitions; only
            matters with ``drop_last_transition=False``.
        drop_last_transition: leave out ``TimeLimit.truncated`` transitions (the paper).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        drop_last_transition: bool = True,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("PaperReplayBuffer does not support optimize_memory_usage=True")
        if drop_last_transition and n_envs != 1:
            raise ValueError(f"drop_last_transition=True needs n_envs=1, got n_envs={n_envs}")
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(
                f"PaperReplayBuffer needs a flat Box observation space, got {observation_space}"
            )
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.drop_last_transition = drop_last_transition
        self.n_dropped = 0
        """Number of transitions left out by the replay rule."""
        # done·(1 − timeout), kept at insertion time so sampling indexes one array, not two.
        self.terminals = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self._make_views()

    def _make_views(self) -> None:
        obs_dim = self.obs_shape[0]
        self._obs_t = th.from_numpy(self.observations).view(-1, obs_dim)
        self._next_obs_t = th.from_numpy(self.next_observations).view(-1, obs_dim)
        self._actions_t = th.from_numpy(self.actions).view(-1, self.action_dim)
        self._rewards_t = th.from_numpy(self.rewards).view(-1, 1)
        self._terminals_t = th.from_numpy(self.terminals).view(-1, 1)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for name in _VIEW_NAMES:
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._make_views()

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one transition per env, or none for the last one of a successful episode."""
        if self.drop_last_transition and infos[0].get("TimeLimit.truncated", False):
            self.n_dropped += 1
            return
        pos = self.pos
        super().add(obs, next_obs, action, reward, done, infos)
        self.terminals[pos] = self.dones[pos] * (1.0 - self.timeouts[pos])

    def _upper(self) -> int:
        return (self.buffer_size if self.full else self.pos) * self.n_envs

    def sample_indices(self, batch_size: int) -> th.Tensor:
        """Indices of a uniform mini-batch (with replacement) into :meth:`storage`."""
        upper = self._upper()
        if upper == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return th.randint(upper, (batch_size,))

    def storage(self) -> TensorBatch:
        """The whole storage as CPU tensors sharing memory with the buffer, one row per slot.

        ``storage()[k].index_select(0, sample_indices(n))`` is what :meth:`sample_tensors`
        returns (on the CPU).
        """
        return TensorBatch(
            self._obs_t, self._actions_t, self._next_obs_t, self._terminals_t, self._rewards_t
        )

    def sample_tensors(self, batch_size: int) -> TensorBatch:
        """Sample a uniform mini-batch (with replacement) as plain tensors.

        Args:
            batch_size: number of transitions.

        Returns:
            The batch; ``dones`` already excludes bootstrapped time-outs.
        """
        idx = self.sample_indices(batch_size)
        batch = TensorBatch(
            self._obs_t.index_select(0, idx),
            self._actions_t.index_select(0, idx),
            self._next_obs_t.index_select(0, idx),
            self._terminals_t.index_select(0, idx),
            self._rewards_t.index_select(0, idx),
        )
        if self.device.type != "cpu":
            batch = TensorBatch(*(t.to(self.device, non_blocking=True) for t in batch))
        return batch

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """SB3's sampling API, served by :meth:`sample_tensors` (no VecNormalize support)."""
        if env is not None:
            raise ValueError("PaperReplayBuffer does not support VecNormalize")
        b = self.sample_tensors(batch_size)
        return ReplayBufferSamples(
            b.observations, b.actions, b.next_observations, b.dones, b.rewards
        )
