"""Double DQN as trained in the paper (Hoel et al. 2018, §II-B and §II-C.3; docs/training.md).

:class:`DoubleDQN` is a subclass of SB3's :class:`~stable_baselines3.DQN`. It changes only
what the paper needs, at SB3's hooks:

* ``train()``: the Double DQN target ``r + γ·Q_target(s', argmax_a Q_online(s', a))``
  (:func:`~truck_lanes.agents.manual.double_q_target`), instead of SB3's ``max_a Q_target``;
  Huber loss with δ = 1 (the paper's error clipping to [−1, 1]); no gradient-norm clipping
  unless ``max_grad_norm`` is set. A replay buffer whose samples carry importance-sampling
  ``weights`` and ``indices`` (prioritized replay) gets weighted losses and, after each
  update, ``update_priorities(indices, |δ|)``.
* ε-greedy exploration that decays linearly over an absolute number of environment steps
  (paper: 1 → 0.1 over 500,000), computed from ``num_timesteps``, so it does not depend on
  the ``total_timesteps`` given to ``learn()`` and stays right after a resume.
* RMSProp (``torch.optim.RMSprop(lr=2.5e-4, alpha=0.9, eps=1e-7)``) as the default optimizer.
  Keras ≤ 2.2 (2018) computed ``p -= lr·g / (sqrt(v) + ε)``, ε outside the root, exactly as
  torch does; tf.keras ≥ 2.3 moved ε inside the root. We follow the 2018 form.
* The replay rule of :class:`~truck_lanes.agents.buffers.PaperReplayBuffer`
  (``drop_last_transition``).

The defaults are the paper's hyperparameters, taken from
:class:`~truck_lanes.agents.config.TrainConfig`, their one source (``python -m
truck_lanes.run`` builds the model from the same dataclass through
:func:`~truck_lanes.agents.training.make_model`).

Each update runs on one of two engines, the same mathematics (tests compare them):

* SB3's autograd and ``torch.optim.RMSprop``: the reference, for any network and optimizer;
* :class:`~truck_lanes.agents.manual.HandWrittenEngine`, the whole update written by hand
  for the paper's two networks with plain RMSprop (``manual_grad``), as one function that
  ``compile_update`` runs through ``torch.compile`` on a CPU; the compiled call also returns
  the greedy action for the next step. ``train()`` reads "engine update, else the autograd
  loop".

Action selection calls the Q-network directly instead of SB3's ``predict``. Save and load
go through SB3 (``DoubleDQN.load(path)``).
"""

from __future__ import annotations

import io
import pathlib
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.dqn.policies import DQNPolicy

from truck_lanes.agents.buffers import PaperReplayBuffer, TensorBatch
from truck_lanes.agents.config import TrainConfig
from truck_lanes.agents.manual import (
    HandWrittenEngine,
    double_q_target,
    huber_loss,
    resolve_precision,
)
from truck_lanes.agents.per import PrioritizedReplayBuffer

_PAPER = TrainConfig()
"""The paper's hyperparameters (Table II): the defaults of TrainConfig are their one source."""

FUSE_MAX_PARAMS = 50_000
"""Below this many parameters the net is overhead-bound and ``cat(s, s')`` is one forward;
above it the net is arithmetic-bound and s' goes through a separate no-grad forward, which
saves the backward pass over the s' half. Either way the same numbers."""


def flat_obs_shape(space: spaces.Space[Any]) -> tuple[int, ...]:
    """The shape of one observation of a Box space."""
    assert space.shape is not None
    return tuple(space.shape)


def _samples_uniformly(buffer: ReplayBuffer | None) -> bool:
    """The buffer is a PaperReplayBuffer with its own uniform sampling (not overridden)."""
    return isinstance(buffer, PaperReplayBuffer) and type(buffer).sample is PaperReplayBuffer.sample


def paper_policy_kwargs(
    policy_kwargs: dict[str, Any] | None = None,
    *,
    rmsprop_alpha: float = _PAPER.rmsprop_alpha,
    rmsprop_eps: float = _PAPER.rmsprop_eps,
) -> dict[str, Any]:
    """``policy_kwargs`` with the paper's optimizer (RMSProp) where they name none.

    Args:
        policy_kwargs: SB3 policy arguments, e.g. from
            :func:`~truck_lanes.agents.networks.net_policy_kwargs`.
        rmsprop_alpha: RMSProp decay ρ (torch ``alpha``).
        rmsprop_eps: RMSProp ε, outside the square root (see the module doc).
    """
    kwargs = dict(policy_kwargs or {})
    if "optimizer_class" not in kwargs:
        kwargs["optimizer_class"] = th.optim.RMSprop
        kwargs["optimizer_kwargs"] = {
            "alpha": rmsprop_alpha,
            "eps": rmsprop_eps,
            "foreach": True,
            **kwargs.get("optimizer_kwargs", {}),
        }
    return kwargs


class PaperDQNPolicy(DQNPolicy):
    """SB3's MLP ``DQNPolicy`` whose ``set_training_mode`` skips a switch to the mode it is in.

    SB3 calls ``set_training_mode(False)`` before every rollout (with ``train_freq = 1``, every
    env step); the recursive ``Module.train`` costs about 40 µs there, for networks that
    have no dropout or batch norm to switch.
    """

    def set_training_mode(self, mode: bool) -> None:
        """Put the policy in training (True) or evaluation (False) mode, if not there yet."""
        if self.training == mode and self.q_net.training == mode:
            return
        super().set_training_mode(mode)


class DoubleDQN(DQN):
    """Double DQN with the paper's defaults (Hoel, Wolff & Laine, ITSC 2018, Table II).

    Paper: https://arxiv.org/abs/1803.10056; Double DQN: https://arxiv.org/abs/1509.06461.

    The arguments are SB3 DQN's, with these differences: the defaults are the paper's
    (:class:`~truck_lanes.agents.config.TrainConfig`);
    ``exploration_fraction`` is replaced by ``exploration_steps`` (absolute); ``max_grad_norm``
    defaults to ``None`` (no clipping, as in the paper); ``drop_last_transition`` switches the
    paper's replay rule (used when ``replay_buffer_class`` is None or
    :class:`PaperReplayBuffer`). Pass arguments by keyword.

    Args:
        policy: "MlpPolicy" or a DQNPolicy class.
        env: the training env.
        learning_rate: RMSProp learning rate η.
        buffer_size: replay memory M_replay.
        learning_starts: N_start, steps of uniform random actions before learning.
        batch_size: mini-batch M_mini.
        tau: target update coefficient (1 = hard copy).
        gamma: discount γ.
        train_freq: env steps between training calls.
        gradient_steps: gradient steps per training call.
        replay_buffer_class: defaults to :class:`PaperReplayBuffer`.
        replay_buffer_kwargs: extra buffer arguments.
        optimize_memory_usage: unsupported by PaperReplayBuffer.
        n_steps: must be 1: the update is the paper's 1-step target (n-step buffers are
            rejected too).
        target_update_interval: N_update, env steps between target copies.
        exploration_steps: N_ε-end, env steps over which ε decays linearly.
        exploration_initial_eps: ε_start.
        exploration_final_eps: ε_end.
        max_grad_norm: gradient-norm clipping; None = none.
        drop_last_transition: the paper's replay rule, see :mod:`truck_lanes.agents.buffers`.
        shield_penalty: under a safety layer, the reward of a terminal transition stored for
            each refused action besides the executed one; None = only the executed one.
        stats_window_size: SB3 rollout statistics window.
        tensorboard_log: SB3 TensorBoard folder.
        policy_kwargs: e.g. from :func:`truck_lanes.agents.networks.net_policy_kwargs`; the
            optimizer defaults to RMSProp.
        verbose: SB3 verbosity.
        seed: seed of SB3's generators.
        device: torch device.
        fuse_next_forward: one online forward over ``cat(s, s')`` in the autograd engine;
            None = decide by size.
        manual_grad: update with the hand-written engine
            (:class:`~truck_lanes.agents.manual.HandWrittenEngine`; the same gradients, far
            fewer ops) where it applies: the paper's networks, plain RMSprop. None = where it
            applies, False = always autograd, True = raise if the network is unsupported.
        compile_update: run the hand-written engine through ``torch.compile`` (CPU only):
            each whole update (batch gather, both forwards, target, backward, RMSprop) as
            one compiled function, the same mathematics, faster after a compile at the
            first update (docs/training.md, "Speed"). Needs a C++ compiler; if compiling
            fails, training goes on uncompiled with a warning.
        precision: "fp32", or "bf16": the hand-written engine's hidden-layer matmuls in
            bfloat16 on the CPU's AMX units, with float32 parameters, RMSprop state, targets
            and loss (:func:`~truck_lanes.agents.manual.q_forward`). Without AMX, float32
            with a warning; the autograd engine always runs float32.
        _init_setup_model: SB3's constructor contract (load passes False).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        **DQN.policy_aliases,
        "MlpPolicy": PaperDQNPolicy,
    }

    def __init__(
        self,
        policy: str | type[DQNPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = _PAPER.learning_rate,
        buffer_size: int = _PAPER.buffer_size,
        learning_starts: int = _PAPER.learning_starts,
        batch_size: int = _PAPER.batch_size,
        tau: float = 1.0,
        gamma: float = _PAPER.gamma,
        train_freq: int | tuple[int, str] = _PAPER.train_freq,
        gradient_steps: int = _PAPER.gradient_steps,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = _PAPER.target_update_interval,
        exploration_steps: int = _PAPER.exploration_steps,
        exploration_initial_eps: float = _PAPER.exploration_initial_eps,
        exploration_final_eps: float = _PAPER.exploration_final_eps,
        max_grad_norm: float | None = _PAPER.max_grad_norm,
        drop_last_transition: bool = _PAPER.drop_last_transition,
        shield_penalty: float | None = _PAPER.shield_penalty,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        fuse_next_forward: bool | None = None,
        manual_grad: bool | None = None,
        compile_update: bool = _PAPER.compile_update,
        precision: str = "fp32",
        _init_setup_model: bool = True,
    ) -> None:
        if exploration_steps <= 0:
            raise ValueError(f"exploration_steps={exploration_steps}: must be > 0")
        if n_steps != 1 or (
            replay_buffer_class is not None and issubclass(replay_buffer_class, NStepReplayBuffer)
        ):
            raise ValueError(
                f"n_steps={n_steps}, replay_buffer_class="
                f"{getattr(replay_buffer_class, '__name__', None)}: DoubleDQN does 1-step "
                "updates only (n_steps=1, the paper), without n-step replay buffers"
            )
        resolve_precision(precision)  # fails early on a bad name
        self.drop_last_transition = drop_last_transition
        self.shield_penalty = shield_penalty
        if replay_buffer_class is None or issubclass(replay_buffer_class, PaperReplayBuffer):
            replay_buffer_class = replay_buffer_class or PaperReplayBuffer
            replay_buffer_kwargs = {
                "drop_last_transition": drop_last_transition,
                **(replay_buffer_kwargs or {}),
            }
            if issubclass(replay_buffer_class, PrioritizedReplayBuffer):
                # train() reports |δ| through update_priorities; the buffer insists on it.
                replay_buffer_kwargs["reports_td_errors"] = True
        super().__init__(
            policy=policy,
            env=env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            target_update_interval=target_update_interval,
            # Unused: ε follows exploration_steps (see epsilon_at). SB3's DQN still builds
            # its progress-based schedule from this value, so keep it valid.
            exploration_fraction=1.0,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,  # type: ignore[arg-type]
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=paper_policy_kwargs(policy_kwargs),
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.exploration_steps = exploration_steps
        self.fuse_next_forward = fuse_next_forward
        self.manual_grad = manual_grad
        self.compile_update = compile_update
        self.precision = precision
        if _init_setup_model:
            self._setup_model()

    # ----------------------------------------------------------------- model set-up

    def _setup_model(self) -> None:
        super()._setup_model()
        n_params = sum(p.numel() for p in self.q_net.parameters())
        cat = self.fuse_next_forward
        self._cat_next_obs = bool(n_params < FUSE_MAX_PARAMS) if cat is None else bool(cat)
        """The autograd engine's online forward goes over ``cat(s, s')`` (see FUSE_MAX_PARAMS)."""
        self._engine = HandWrittenEngine.bind(self, getattr(self, "manual_grad", None))
        """The hand-written update where it applies to the networks (see ``manual_grad``)."""
        self.exploration_rate = self.epsilon_at(self.num_timesteps)

    def _online(self, obs: th.Tensor) -> th.Tensor:
        # QNetwork.forward minus preprocess_obs, which is the identity for float32 Box obs.
        q = self.q_net
        return q.q_net(q.features_extractor(obs))

    def _target(self, obs: th.Tensor) -> th.Tensor:
        q = self.q_net_target
        return q.q_net(q.features_extractor(obs))

    # ----------------------------------------------------------------- exploration

    def epsilon_at(self, num_timesteps: int) -> float:
        """ε of the ε-greedy policy after ``num_timesteps`` env steps (linear, then flat)."""
        frac = min(1.0, num_timesteps / self.exploration_steps)
        return self.exploration_initial_eps + frac * (
            self.exploration_final_eps - self.exploration_initial_eps
        )

    def _on_step(self) -> None:
        """Target update (every ``target_update_interval`` env steps) and ε."""
        self._n_calls += 1
        if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
            self.update_target()
        self.exploration_rate = self.epsilon_at(self.num_timesteps)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)
        if isinstance(self.replay_buffer, PrioritizedReplayBuffer):
            self._per_on_step(self.replay_buffer)

    def _per_on_step(self, buffer: PrioritizedReplayBuffer) -> None:
        """β follows ``num_timesteps``, like ε; log β, the max priority and the mean IS weight."""
        buffer.set_timesteps(self.num_timesteps)
        self.logger.record("train/per_beta", buffer.beta)
        self.logger.record("train/per_max_priority", buffer.max_priority)
        mean_weight = buffer.last_mean_weight
        if mean_weight == mean_weight:  # not NaN: a batch was sampled since the last read
            self.logger.record_mean("train/per_mean_is_weight", mean_weight)
            buffer.last_mean_weight = float("nan")

    def load_replay_buffer(
        self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True
    ) -> None:
        """SB3's ``load_replay_buffer``; a prioritized buffer's β follows this model's steps."""
        super().load_replay_buffer(path, truncate_last_traj=truncate_last_traj)
        if isinstance(self.replay_buffer, PrioritizedReplayBuffer):
            self.replay_buffer.set_timesteps(self.num_timesteps)

    @th.no_grad()
    def update_target(self) -> None:
        """Set θ⁻ ← τ·θ + (1 − τ)·θ⁻ (a hard copy for the paper's τ = 1)."""
        online: list[th.Tensor] = list(self.q_net.parameters())
        target: list[th.Tensor] = list(self.q_net_target.parameters())
        if self.tau == 1.0:
            th._foreach_copy_(target, online)
        else:
            th._foreach_lerp_(target, online, self.tau)

    @th.no_grad()
    def q_values(self, obs: np.ndarray | th.Tensor) -> th.Tensor:
        """(B, n_actions) Q-values of the online net for a (B, obs_dim) batch."""
        x = th.as_tensor(obs, dtype=th.float32, device=self.device)
        if x.dim() == 1:
            x = x.unsqueeze(0)
        return self._engine.q_values(x) if self._engine is not None else self._online(x)

    @th.no_grad()
    def greedy_actions(self, obs: np.ndarray | th.Tensor) -> np.ndarray:
        """Greedy actions of the online net for a (B, obs_dim) batch."""
        return self.q_values(obs).argmax(dim=1).cpu().numpy()

    @th.no_grad()
    def q_values_of(self, obs: np.ndarray) -> np.ndarray:
        """The online net's Q-values ``(n_actions,)`` for one observation (the shield's)."""
        return self.q_values(np.asarray(obs).reshape(1, -1))[0].cpu().numpy()

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # Under a safety layer the replay stores the executed action, so that every stored
        # transition is one the env made (docs/safety.md, "Shielded training").
        executed = [info.get("safety", {}).get("action") for info in infos]
        # The agent's own actions: ``buffer_action`` is only rebound below, never changed.
        wanted = buffer_action
        if any(a is not None for a in executed):
            buffer_action = np.array(buffer_action, copy=True)
            for i, a in enumerate(executed):
                if a is not None:
                    buffer_action[i] = a
        if self.shield_penalty is not None:
            self._store_refusals(replay_buffer, wanted, buffer_action, infos)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def _store_refusals(
        self,
        replay_buffer: ReplayBuffer,
        wanted: np.ndarray,
        executed: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store each refused action as a terminal transition with ``shield_penalty``.

        Only the executed action is ever simulated, so a refused one would otherwise never get
        a target: its Q-value follows the others', the greedy policy keeps choosing it, and the
        agent learns to lean on the shield. The shield found that no continuation after it
        survives, so it is scored like the end it leads to. Its next state is never read (the
        transition is terminal); the current observation stands in for it.
        """
        # SB3's own choice of the observation that a transition starts from.
        last = self._last_obs if self._vec_normalize_env is None else self._last_original_obs
        assert last is not None
        obs = np.asarray(last)
        for i, info in enumerate(infos):
            if not info.get("safety", {}).get("intervention") or wanted[i] == executed[i]:
                continue
            replay_buffer.add(
                obs[i : i + 1],
                obs[i : i + 1],
                np.asarray(wanted[i : i + 1]),
                np.array([self.shield_penalty], dtype=np.float32),
                np.array([True]),
                [{}],
            )

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        # The same draws as SB3's DQN.predict (one np.random.rand() per call, then a uniform
        # action per env), with the greedy branch calling the Q-network directly.
        if self.num_timesteps < learning_starts or np.random.rand() < self.exploration_rate:  # noqa: NPY002 (SB3's generator)
            action = np.array([self.action_space.sample() for _ in range(n_envs)])
        else:
            assert self._last_obs is not None
            cached = self._engine.greedy_action(self._last_obs) if self._engine else None
            if cached is not None:
                action = cached
            else:
                action = self.greedy_actions(self._last_obs)  # type: ignore[arg-type]
        return action, action

    # ----------------------------------------------------------------- learning

    double_q_target = staticmethod(double_q_target)

    def _sample(self, batch_size: int) -> tuple[TensorBatch, th.Tensor | None, Any]:
        """A mini-batch, its importance-sampling weights (B,) and its buffer indices.

        The weights and indices are None unless the buffer's samples carry ``weights``
        (prioritized replay: then also ``indices``, handed back to ``update_priorities``).
        """
        buffer = self.replay_buffer
        if _samples_uniformly(buffer):
            assert isinstance(buffer, PaperReplayBuffer)
            return buffer.sample_tensors(batch_size), None, None
        data = buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
        if getattr(data, "discounts", None) is not None:
            raise ValueError(
                f"{type(buffer).__name__} returns n-step discounts: DoubleDQN does 1-step "
                "updates only (n_steps=1, the paper)"
            )
        batch = TensorBatch(
            data.observations, data.actions, data.next_observations, data.dones, data.rewards
        )
        weights = getattr(data, "weights", None)
        if weights is None:
            return batch, None, None
        indices = getattr(data, "indices", None)
        if indices is None:
            raise ValueError(
                f"{type(buffer).__name__}.sample() returns weights but no indices: DoubleDQN "
                "needs both, to hand |δ| back through update_priorities(indices, td_abs)"
            )
        weights = th.as_tensor(weights, dtype=th.float32, device=batch.observations.device)
        return batch, weights.view(-1), indices

    def _loss(
        self, batch: TensorBatch, weights: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """The autograd engine's loss: (weighted) mean Huber loss and |δ| (B,), detached."""
        obs, actions, next_obs, dones, rewards = batch
        if self._cat_next_obs:
            q_all = self._online(th.cat((obs, next_obs)))
            q, next_q_online = q_all.split(obs.shape[0])
            next_q_online = next_q_online.detach()
        else:
            q = self._online(obs)
            with th.no_grad():
                next_q_online = self._online(next_obs)
        with th.no_grad():
            next_q_target = self._target(next_obs)
        target = double_q_target(rewards, dones, self.gamma, next_q_online, next_q_target)
        q_taken = q.gather(1, actions)
        td_abs = (q_taken - target).detach().abs().view(-1)
        return huber_loss(q_taken, target, weights), td_abs

    def _autograd_update(
        self, batch: TensorBatch, weights: th.Tensor | None
    ) -> tuple[th.Tensor, th.Tensor]:
        """One update of the reference engine: SB3's autograd and the torch optimizer."""
        optimizer = self.policy.optimizer
        loss, td_abs = self._loss(batch, weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.max_grad_norm is not None:
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
        optimizer.step()
        return loss, td_abs

    def engine_batch(self, batch_size: int) -> tuple[TensorBatch, th.Tensor, th.Tensor | None, Any]:
        """A mini-batch for the hand-written engine: (storage, rows, weights, indices).

        With the paper's uniform replay on a CPU, the storage is the whole replay memory and
        the batch is gathered inside the (compiled) update; otherwise the storage is a
        sampled batch (see :meth:`_sample`) and the rows are all of it.
        """
        buffer = self.replay_buffer
        if self.device.type == "cpu" and _samples_uniformly(buffer):
            assert isinstance(buffer, PaperReplayBuffer)
            return buffer.storage(), buffer.sample_indices(batch_size), None, None
        batch, weights, indices = self._sample(batch_size)
        return batch, th.arange(batch.observations.shape[0], device=self.device), weights, indices

    def train(self, gradient_steps: int, batch_size: int = 32) -> None:
        """Do ``gradient_steps`` Double DQN updates on mini-batches from the replay buffer.

        Uniform replay (the paper) samples uniformly and weights every sample alike. A buffer
        whose samples carry ``weights`` (B,) and ``indices`` (prioritized replay) gets each
        update's importance-sampling weights in the Huber loss, and its per-sample
        |δ| = |y − Q(s, a)| (a (B,) tensor, detached, before the update) through
        ``replay_buffer.update_priorities(indices, td_abs)``.
        """
        self._update_learning_rate(self.policy.optimizer)
        engine = self._engine
        loss = th.zeros(())
        if engine is not None and engine.ready(self):
            if gradient_steps > 0:
                loss, _ = engine.update(self, gradient_steps, batch_size)
        else:
            for _ in range(gradient_steps):
                batch, weights, indices = self._sample(batch_size)
                loss, td_abs = self._autograd_update(batch, weights)
                if weights is not None:
                    self.replay_buffer.update_priorities(indices, td_abs)  # type: ignore[union-attr]
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        # An ensemble's loss is one per member: their mean.
        self.logger.record("train/loss", (loss if loss.dim() == 0 else loss.mean()).item())

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_cat_next_obs",
            "_engine",
        ]
