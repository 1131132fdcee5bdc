"""Prioritized experience replay, proportional variant (Schaul et al., ICLR 2016).

Paper: https://arxiv.org/abs/1511.05952. Hoel et al. (2018, Sect. V) name it as the next
thing to try; SB3 has none (docs/training.md, "Prioritized experience replay").

:class:`PrioritizedReplayBuffer` is a :class:`~truck_lanes.agents.buffers.PaperReplayBuffer`
(so an SB3 ``ReplayBuffer``, with the paper's ``drop_last_transition`` rule) that samples
transition ``i`` with probability ``P(i) = p_i^α / Σ_k p_k^α``, ``p_i = |δ_i| + ε``, and
returns the importance-sampling weights ``w_i = (N·P(i))^(−β) / max_j w_j`` with each batch.
A new transition gets the largest priority seen so far, so it is replayed at least once soon.
β grows linearly from β0 to 1 over ``beta_steps`` env steps, a function of the algorithm's
``num_timesteps`` (like ε in :class:`~truck_lanes.agents.dqn.DoubleDQN`), so it is right after
a resume.

The priorities ``p^α`` sit in a sum tree (for sampling) and a min tree (for ``max_j w_j``,
which belongs to the least likely transition), two flat float64 arrays in heap order.
Sampling a batch of B and updating B priorities are compiled loops of B·log2(N) steps
(numba); nothing loops over the buffer. Each parent is recomputed from its two children, so
the root is always the pairwise sum of the leaves and never drifts.

The algorithm must report each batch's TD errors back through :meth:`update_priorities`.
Stock SB3 ``DQN`` never does, so the buffer refuses to be built unless its owner passes
``reports_td_errors=True``, which :class:`DoubleDQN` does.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecNormalize

from truck_lanes.agents.buffers import PaperReplayBuffer
from truck_lanes.agents.config import ReplayConfig

_DEFAULTS = ReplayConfig(name="per")
PER_ALPHA = _DEFAULTS.alpha
"""Priority exponent α (Schaul et al. 2016, Table 3, proportional; sources in ReplayConfig)."""
PER_BETA0 = _DEFAULTS.beta0
"""Importance-sampling exponent β at step 0 (Schaul et al. 2016, Table 3, proportional)."""
PER_BETA_STEPS = _DEFAULTS.beta_steps
"""Env steps over which β reaches 1 (the paper's 2M-step run)."""
PER_EPS = _DEFAULTS.eps
"""ε in ``p = |δ| + ε``, which keeps every transition sampleable."""

NEEDS_DOUBLE_DQN = (
    "PrioritizedReplayBuffer needs an algorithm that reports each batch's TD errors through "
    "update_priorities(); stock SB3 DQN never does, so its priorities would never change. "
    "Use truck_lanes.agents.DoubleDQN(replay_buffer_class=PrioritizedReplayBuffer), which "
    "passes reports_td_errors=True."
)


class PrioritizedReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` plus the importance-sampling weights and slot indices."""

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
    weights: th.Tensor
    """(B,) float32 importance-sampling weights, max 1 over the whole buffer."""
    indices: np.ndarray
    """(B,) int64 flat slot indices, to pass back to ``update_priorities``."""


# ----------------------------------------------------------------- the trees (compiled)


@numba.njit(cache=True)
def _tree_set(
    sum_tree: np.ndarray, min_tree: np.ndarray, leaf0: int, idx: np.ndarray, values: np.ndarray
) -> None:  # pragma: no cover (compiled)
    for k in range(idx.shape[0]):
        i = idx[k] + leaf0
        sum_tree[i] = values[k]
        min_tree[i] = values[k]
        i //= 2
        while i >= 1:
            sum_tree[i] = sum_tree[2 * i] + sum_tree[2 * i + 1]
            min_tree[i] = min(min_tree[2 * i], min_tree[2 * i + 1])
            i //= 2


@numba.njit(cache=True)
def _tree_find(
    sum_tree: np.ndarray, leaf0: int, targets: np.ndarray
) -> np.ndarray:  # pragma: no cover (compiled)
    out = np.empty(targets.shape[0], dtype=np.int64)
    for k in range(targets.shape[0]):
        v = targets[k]
        i = 1
        while i < leaf0:
            left = 2 * i
            # Go right only into mass: rounding can leave v a hair above a subtree's sum,
            # and this keeps the walk off the zero leaves of empty slots.
            if v < sum_tree[left] or sum_tree[left + 1] <= 0.0:
                i = left
            else:
                v -= sum_tree[left]
                i = left + 1
        out[k] = i - leaf0
    return out


@numba.njit(cache=True)
def _sample_kernel(
    sum_tree: np.ndarray,
    min_tree: np.ndarray,
    leaf0: int,
    upper: int,
    u: np.ndarray,
    beta: float,
) -> tuple[np.ndarray, np.ndarray, float]:  # pragma: no cover (compiled)
    # Stratified: target k is uniform in the k-th of B equal segments of the total.
    b = u.shape[0]
    seg = sum_tree[1] / b
    targets = (np.arange(b) + u) * seg
    idx = np.minimum(_tree_find(sum_tree, leaf0, targets), upper - 1)
    weights = np.empty(b, dtype=np.float32)
    # w_i / max_j w_j = (N·P(i))^(−β) / (N·P_min)^(−β) = (p_i^α / p_min^α)^(−β).
    p_min = min_tree[1]
    total_w = 0.0
    for k in range(b):
        w = (sum_tree[leaf0 + idx[k]] / p_min) ** (-beta)
        weights[k] = w
        total_w += w
    return idx, weights, total_w / b


@numba.njit(cache=True)
def _update_kernel(
    sum_tree: np.ndarray,
    min_tree: np.ndarray,
    leaf0: int,
    capacity: int,
    idx: np.ndarray,
    td_abs: np.ndarray,
    eps: float,
    alpha: float,
) -> float:  # pragma: no cover (compiled)
    # Returns the largest new p, or -1 (bad index) / -2 (bad |δ|) before touching the trees.
    p_max = 0.0
    for k in range(idx.shape[0]):
        if idx[k] < 0 or idx[k] >= capacity:
            return -1.0
        d = td_abs[k]
        if not (d >= 0.0 and d < np.inf):
            return -2.0
        p_max = max(p_max, d + eps)
    values = (td_abs + eps) ** alpha
    _tree_set(sum_tree, min_tree, leaf0, idx, values)
    return p_max


class SumMinTree:
    """A sum tree and a min tree over ``capacity`` leaves (values ``p^α``).

    Unset leaves are 0 in the sum tree and +inf in the min tree, so they are never sampled and
    never the minimum.

    Args:
        capacity: number of leaves.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity={capacity} must be >= 1")
        self.capacity = capacity
        self.leaf0 = 1 << max(0, int(capacity - 1).bit_length())
        self.sum = np.zeros(2 * self.leaf0, dtype=np.float64)
        self.min = np.full(2 * self.leaf0, np.inf, dtype=np.float64)

    @property
    def total(self) -> float:
        """Sum of all leaves."""
        return float(self.sum[1])

    @property
    def min_value(self) -> float:
        """Smallest set leaf (+inf when none is set)."""
        return float(self.min[1])

    def leaves(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Leaf values (all ``capacity`` of them, or those at ``idx``)."""
        if idx is None:
            return self.sum[self.leaf0 : self.leaf0 + self.capacity]
        return self.sum[self.leaf0 + idx]

    def set(self, idx: np.ndarray, values: np.ndarray) -> None:
        """Set leaves ``idx`` to ``values`` (for a repeated index the last value wins)."""
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        values = np.ascontiguousarray(values, dtype=np.float64)
        if idx.shape != values.shape or idx.ndim != 1:
            raise ValueError(f"idx {idx.shape} and values {values.shape} must be equal 1-D shapes")
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            raise IndexError(f"leaf index out of range [0, {self.capacity})")
        _tree_set(self.sum, self.min, self.leaf0, idx, values)

    def find(self, targets: np.ndarray) -> np.ndarray:
        """For each target in [0, total), the leaf whose prefix-sum interval holds it."""
        return _tree_find(self.sum, self.leaf0, np.ascontiguousarray(targets, dtype=np.float64))


# ----------------------------------------------------------------- the buffer


class PrioritizedReplayBuffer(PaperReplayBuffer):
    """Proportional prioritized replay (Schaul et al. 2016) on top of :class:`PaperReplayBuffer`.

    Use it as ``DoubleDQN(..., replay_buffer_class=PrioritizedReplayBuffer,
    replay_buffer_kwargs={"alpha": 0.6, ...})``. :meth:`sample` returns
    :class:`PrioritizedReplayBufferSamples`; the algorithm multiplies each sample's loss by
    ``weights`` and passes ``indices`` and ``|δ|`` to :meth:`update_priorities`.

    Args:
        buffer_size: capacity in transitions.
        observation_space: the env's observation space (a flat Box).
        action_space: the env's action space.
        device: torch device of the sampled tensors.
        n_envs: number of parallel envs.
        optimize_memory_usage: not supported.
        handle_timeout_termination: see :class:`PaperReplayBuffer`.
        drop_last_transition: the paper's replay rule, see :class:`PaperReplayBuffer`.
        alpha: priority exponent α in (0, 1] (towards 0: uniform).
        beta0: importance-sampling exponent at step 0.
        beta_steps: env steps over which β grows linearly from ``beta0`` to 1.
        eps: ε in ``p = |δ| + ε`` (> 0, so that no transition becomes unsampleable).
        reports_td_errors: the owner promises to call :meth:`update_priorities` after every
            :meth:`sample`; :class:`~truck_lanes.agents.dqn.DoubleDQN` sets it. False (what
            stock SB3 DQN leaves it at) raises.

    Raises:
        ValueError: ``reports_td_errors`` is false, or a parameter is out of range.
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
        alpha: float = PER_ALPHA,
        beta0: float = PER_BETA0,
        beta_steps: int = PER_BETA_STEPS,
        eps: float = PER_EPS,
        reports_td_errors: bool = False,
    ) -> None:
        if not reports_td_errors:
            raise ValueError(NEEDS_DOUBLE_DQN)
        # The one home of the ranges (and of the defaults with their sources).
        ReplayConfig(name="per", alpha=alpha, beta0=beta0, beta_steps=beta_steps, eps=eps)
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            drop_last_transition=drop_last_transition,
        )
        self.alpha = float(alpha)
        self.beta0 = float(beta0)
        self.beta_steps = int(beta_steps)
        self.eps = float(eps)
        self.tree = SumMinTree(self.buffer_size * self.n_envs)
        self.max_priority = 1.0
        """Largest ``p = |δ| + ε`` seen so far (1 before the first update, as in the paper)."""
        self.num_timesteps = 0
        """The owner's env-step count, which β follows; set with :meth:`set_timesteps`."""
        self.last_mean_weight = float("nan")
        """Mean IS weight of the last sampled batch (for TensorBoard)."""

    # ------------------------------------------------------------- β

    def beta_at(self, num_timesteps: int) -> float:
        """β after ``num_timesteps`` env steps: linear from β0 to 1, then 1."""
        frac = min(1.0, max(0, num_timesteps) / self.beta_steps)
        return self.beta0 + frac * (1.0 - self.beta0)

    @property
    def beta(self) -> float:
        """The current β, from :attr:`num_timesteps`."""
        return self.beta_at(self.num_timesteps)

    def set_timesteps(self, num_timesteps: int) -> None:
        """Tell the buffer the owner's env-step count (β follows it)."""
        self.num_timesteps = int(num_timesteps)

    # ------------------------------------------------------------- storage

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store the transitions (unless the replay rule drops them) at the max priority."""
        pos, dropped = self.pos, self.n_dropped
        super().add(obs, next_obs, action, reward, done, infos)
        if self.n_dropped != dropped:
            return
        rows = np.arange(pos * self.n_envs, (pos + 1) * self.n_envs, dtype=np.int64)
        self.tree.set(rows, np.full(self.n_envs, self.max_priority**self.alpha))

    def priorities(self) -> np.ndarray:
        """``p_i`` of every stored transition, in slot order (a copy)."""
        return self.tree.leaves()[: self._upper()] ** (1.0 / self.alpha)

    # ------------------------------------------------------------- sampling

    def sample_prioritized(self, batch_size: int) -> tuple[th.Tensor, th.Tensor]:
        """Draw a batch of slot indices by priority, with their importance-sampling weights.

        Stratified as in Schaul et al. (Appendix B.2.1): the total priority is cut into
        ``batch_size`` equal segments and one index is drawn uniformly within each (the
        uniform numbers come from torch's global generator, which SB3 seeds).

        Args:
            batch_size: number of transitions.

        Returns:
            ``(indices, weights)``: (B,) int64 flat slot indices (rows of :meth:`storage`) and
            (B,) float32 weights ``(N·P(i))^(−β) / max_j w_j`` on the CPU.
        """
        upper = self._upper()
        if upper == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        tree = self.tree
        u = th.rand(batch_size, dtype=th.float64).numpy()
        idx, weights, mean_weight = _sample_kernel(
            tree.sum, tree.min, tree.leaf0, upper, u, self.beta
        )
        self.last_mean_weight = mean_weight
        return th.from_numpy(idx), th.from_numpy(weights)

    def sample(  # type: ignore[override]
        self, batch_size: int, env: VecNormalize | None = None
    ) -> PrioritizedReplayBufferSamples:
        """A prioritized mini-batch with its weights and indices (SB3's sampling API)."""
        if env is not None:
            raise ValueError("PrioritizedReplayBuffer does not support VecNormalize")
        idx, weights = self.sample_prioritized(batch_size)
        fields = [t.index_select(0, idx) for t in self.storage()]
        if self.device.type != "cpu":
            fields = [t.to(self.device, non_blocking=True) for t in fields]
            weights = weights.to(self.device, non_blocking=True)
        obs, actions, next_obs, dones, rewards = fields
        return PrioritizedReplayBufferSamples(
            obs, actions, next_obs, dones, rewards, weights, idx.numpy()
        )

    def sample_indices(self, batch_size: int) -> th.Tensor:
        """Not available: a prioritized batch comes with weights (use :meth:`sample`)."""
        raise NotImplementedError(
            "PrioritizedReplayBuffer samples with sample() or sample_prioritized(), which "
            "return the importance-sampling weights; uniform sample_indices() would ignore them"
        )

    def sample_tensors(self, batch_size: int) -> Any:
        """Not available: a prioritized batch comes with weights (use :meth:`sample`)."""
        return self.sample_indices(batch_size)

    # ------------------------------------------------------------- priority updates

    def update_priorities(self, indices: np.ndarray | th.Tensor, td_abs: Any) -> None:
        """Set ``p_i = |δ_i| + ε`` for the sampled slots ``indices``.

        Args:
            indices: (B,) slot indices, as returned by :meth:`sample`.
            td_abs: (B,) or (B, 1) absolute TD errors ``|δ|`` (numpy or torch).

        Raises:
            ValueError: shapes differ, or an error is negative or not finite.
        """
        if isinstance(indices, th.Tensor):
            indices = indices.detach().cpu().numpy()
        if isinstance(td_abs, th.Tensor):
            td_abs = td_abs.detach().cpu().numpy()
        idx = np.ascontiguousarray(indices, dtype=np.int64).reshape(-1)
        td = np.ascontiguousarray(td_abs, dtype=np.float64).reshape(-1)
        if td.shape != idx.shape:
            raise ValueError(f"update_priorities: {idx.shape} indices but {td.shape} TD errors")
        tree = self.tree
        p_max = _update_kernel(
            tree.sum, tree.min, tree.leaf0, tree.capacity, idx, td, self.eps, self.alpha
        )
        if p_max == -1.0:
            raise IndexError(f"update_priorities: a slot index is outside [0, {tree.capacity})")
        if p_max == -2.0:
            raise ValueError("update_priorities: |δ| must be finite and >= 0")
        self.max_priority = max(self.max_priority, p_max)
