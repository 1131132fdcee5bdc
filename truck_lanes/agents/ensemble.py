"""An ensemble of randomized-prior Double DQNs that knows when it does not know (docs/ensemble.md).

Hoel, Wolff & Laine, "Tactical decision-making in autonomous driving by reinforcement learning
with uncertainty estimation" (IV 2020, https://arxiv.org/abs/2004.10439), after Osband,
Aslanides & Cassirer, "Randomized prior functions for deep reinforcement learning" (NeurIPS
2018, https://arxiv.org/abs/1806.03335):

* K members, each Q_k = f_k + β·p_k: f_k trained, p_k a fixed random network of the same
  architecture, never trained, saved with the model (:class:`EnsemblePolicy`);
* one shared replay memory; each stored transition goes to each member with probability 0.5,
  drawn once when it is stored (:class:`MaskedReplayBuffer`, a mask beside the buffer);
* during training one member, drawn at the start of each episode, acts greedily: no ε-greedy
  exploration beyond that (the author's ``GreedyQPolicy`` for the ensemble; the first
  ``learning_starts`` steps act uniformly at random, as for :class:`DoubleDQN`);
* per member: the Double DQN target, the Huber loss, RMSprop, the target period and the
  paper's drop of the last transition, as in :class:`~truck_lanes.agents.dqn.DoubleDQN`.

All K members are updated by one call of the hand-written update
(:class:`~truck_lanes.agents.manual.HandWrittenEngine`) with their parameters, RMSprop state,
target and prior networks stacked on a leading member axis, each on its own mini-batch.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.dqn.policies import QNetwork
from torch import nn

from truck_lanes.agents.buffers import PaperReplayBuffer, TensorBatch
from truck_lanes.agents.dqn import DoubleDQN, PaperDQNPolicy
from truck_lanes.agents.manual import ManualQNet, q_forward
from truck_lanes.sim.validation import ParamError, check_range

DEFAULT_MEMBERS = 10
"""K, the members of the author's ensemble (Hoel et al. 2020)."""
DEFAULT_PRIOR_SCALE = 90.0
"""β for this package's reward scale (docs/ensemble.md, "The prior scale β")."""
MASK_PROBABILITY = 0.5
"""Chance that a stored transition is given to a member (Hoel et al. 2020, ``adding_prob``)."""


class EnsembleQNet(nn.Module):
    """K Q-networks of one architecture, their parameters stacked on a leading member axis.

    Each parameter of one SB3 ``QNetwork`` becomes a (K, *shape) parameter, in the order of
    ``QNetwork.parameters()``; the forward pass is :func:`~truck_lanes.agents.manual.q_forward`
    with the member axis, one batched multiplication per layer for all K members.

    Args:
        nets: K SB3 QNetworks of one architecture that
            :class:`~truck_lanes.agents.manual.ManualQNet` supports; their parameters are
            copied, the networks themselves are not kept.
        trainable: False for prior networks (never trained).
    """

    def __init__(self, nets: list[QNetwork], trainable: bool = True) -> None:
        super().__init__()
        self.spec = ManualQNet(nets[0]).spec
        self.n_members = len(nets)
        names = [name.replace(".", "__") for name, _ in nets[0].named_parameters()]
        self._names = names
        for i, name in enumerate(names):
            stacked = th.stack([list(n.parameters())[i].detach() for n in nets])
            self.register_parameter(name, nn.Parameter(stacked, requires_grad=trainable))

    def params(self) -> list[th.Tensor]:
        """The stacked parameters, in one network's ``parameters()`` order."""
        return [getattr(self, name) for name in self._names]

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """(K, B, n_actions) Q-values of each member for a (B, obs_dim) batch."""
        x = obs.float()
        return q_forward(self.spec, self.params(), x.expand(self.n_members, *x.shape))[0]

    def set_training_mode(self, mode: bool) -> None:
        """SB3's ``QNetwork.set_training_mode`` (no layer here changes with it)."""
        self.train(mode)


class EnsemblePolicy(PaperDQNPolicy):
    """SB3's DQN policy with K randomized-prior members (see the module doc).

    ``q_net`` and ``q_net_target`` are :class:`EnsembleQNet` s of the trainable parts f_k;
    ``prior`` holds the fixed p_k. The policy's own action (``predict``) is the one of the
    highest mean Q over the members.

    Args:
        observation_space: the env's observation space.
        action_space: the env's action space.
        lr_schedule: SB3's learning-rate schedule.
        n_members: K.
        prior_scale: β in Q_k = f_k + β·p_k.
        **kwargs: SB3 ``DQNPolicy`` arguments (net_arch, features extractor, optimizer).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        n_members: int = DEFAULT_MEMBERS,
        prior_scale: float = DEFAULT_PRIOR_SCALE,
        **kwargs: Any,
    ) -> None:
        check_ensemble(n_members, prior_scale)
        self.n_members = int(n_members)
        self.prior_scale = float(prior_scale)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _members(self, trainable: bool = True) -> EnsembleQNet:
        nets = [super(EnsemblePolicy, self).make_q_net() for _ in range(self.n_members)]
        return EnsembleQNet(nets, trainable=trainable).to(self.device)

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self._members()  # type: ignore[assignment]
        self.q_net_target = self._members()  # type: ignore[assignment]
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.set_training_mode(False)
        self.prior = self._members(trainable=False)
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.q_net.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def member_q_values(self, obs: th.Tensor) -> th.Tensor:
        """(K, B, n_actions): Q_k = f_k + β·p_k of every member."""
        return self.q_net(obs) + self.prior_scale * self.prior(obs)

    def _predict(self, obs: Any, deterministic: bool = True) -> th.Tensor:
        return self.member_q_values(obs).mean(dim=0).argmax(dim=1).reshape(-1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(n_members=self.n_members, prior_scale=self.prior_scale)
        return data


def check_ensemble(n_members: int, prior_scale: float) -> None:
    """Refuse a K below 1 or a negative β, naming the field.

    (One member has no spread to measure; the run config asks for at least 2. K = 1 is
    allowed here for benchmarks against DoubleDQN.)

    Raises:
        ValueError: for a bad value.
    """
    check_range(
        not isinstance(n_members, bool) and isinstance(n_members, int) and n_members >= 1,
        "algo.n_members",
        "an integer >= 1",
        n_members,
    )
    check_range(prior_scale >= 0.0, "algo.prior_scale", ">= 0", prior_scale)


class MaskedReplayBuffer(PaperReplayBuffer):
    """The paper's replay memory plus a member mask: which members see each transition.

    When a transition is stored, each of the K members gets it with probability
    ``mask_probability``, drawn once (SB3's NumPy generator) and kept in ``masks`` (one bool
    per slot and member) until the slot is overwritten. A transition the replay rule drops
    (``drop_last_transition``) gets no mask. Member k samples uniformly (with replacement)
    among the stored transitions of its mask.

    Args:
        buffer_size: capacity in transitions.
        observation_space: the env's observation space.
        action_space: the env's action space.
        n_members: K.
        mask_probability: the chance a member sees a transition.
        **kwargs: :class:`PaperReplayBuffer` arguments.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        n_members: int = DEFAULT_MEMBERS,
        mask_probability: float = MASK_PROBABILITY,
        **kwargs: Any,
    ) -> None:
        if not 0.0 < mask_probability <= 1.0:
            raise ParamError(
                f"mask_probability={mask_probability!r} is out of range: allowed (0, 1]"
            )
        self.n_members = int(n_members)
        self.mask_probability = float(mask_probability)
        self.masks = np.zeros((buffer_size, self.n_members), dtype=bool)
        super().__init__(buffer_size, observation_space, action_space, **kwargs)

    def _make_views(self) -> None:
        super()._make_views()
        self._masks_t = th.from_numpy(self.masks)

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state.pop("_masks_t", None)
        return state

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store the transition (unless the replay rule drops it) and draw its mask."""
        pos, dropped = self.pos, self.n_dropped
        super().add(obs, next_obs, action, reward, done, infos)
        if self.n_dropped == dropped:
            self.masks[pos] = np.random.rand(self.n_members) < self.mask_probability  # noqa: NPY002 (SB3's generator)

    def member_sizes(self) -> np.ndarray:
        """(K,) the number of stored transitions each member sees."""
        return self.masks[: self._upper()].sum(axis=0)

    def sample_member_indices(self, batch_size: int) -> th.Tensor:
        """(K, B) rows into :meth:`storage`: row k uniform among member k's transitions.

        Rejection sampling: uniform candidates over the whole storage, of which each member
        keeps the first ``batch_size`` its mask admits (four times as many candidates as
        needed, so a shortfall has a chance below 1e-9 at p = 0.5; it is then drawn again).

        Raises:
            ValueError: a member sees no stored transition.
        """
        upper = self._upper()
        if upper == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        k = self.n_members
        n_candidates = max(4 * batch_size, int(np.ceil(3 * batch_size / self.mask_probability)))
        members = th.arange(k).unsqueeze(1)
        while True:
            candidates = th.randint(upper, (k, n_candidates))
            admitted = self._masks_t[candidates, members]
            if bool((admitted.sum(dim=1) >= batch_size).all()):
                break
            if not bool(self._masks_t[:upper].any(dim=0).all()):
                raise ValueError("a member of the ensemble sees no stored transition yet")
        # Stable sort of "not admitted": the admitted candidates first, in their drawn order.
        order = th.sort((~admitted).to(th.uint8), dim=1, stable=True).indices[:, :batch_size]
        return candidates.gather(1, order)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> Any:
        """SB3's sampling API is per model, not per member: the ensemble samples by mask."""
        raise NotImplementedError(
            "MaskedReplayBuffer samples per member: use sample_member_indices and storage"
        )


class EnsembleDQN(DoubleDQN):
    """An ensemble of K randomized-prior Double DQNs (Hoel et al. 2020; see the module doc).

    The arguments are :class:`DoubleDQN`'s, plus ``n_members`` (K) and ``prior_scale`` (β);
    ε defaults to 0 (no ε-greedy: the acting member's greedy action, as the author did).
    Prioritized replay, n-step returns and SB3's autograd engine are not supported: the
    replay memory is :class:`MaskedReplayBuffer` and the update the hand-written one.

    Args:
        policy: "MlpPolicy" (:class:`EnsemblePolicy`).
        env: the training env.
        n_members: K, the members (≥ 1; a spread needs ≥ 2).
        prior_scale: β, the weight of each member's fixed prior network.
        exploration_initial_eps: ε_start (0: none).
        exploration_final_eps: ε_end (0: none).
        **kwargs: :class:`DoubleDQN` arguments.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": EnsemblePolicy}

    def __init__(
        self,
        policy: str | type[EnsemblePolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        n_members: int = DEFAULT_MEMBERS,
        prior_scale: float = DEFAULT_PRIOR_SCALE,
        exploration_initial_eps: float = 0.0,
        exploration_final_eps: float = 0.0,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        check_ensemble(n_members, prior_scale)
        if kwargs.get("replay_buffer_class") not in (None, MaskedReplayBuffer):
            raise ValueError(
                f"replay_buffer_class={kwargs['replay_buffer_class'].__name__}: EnsembleDQN "
                "needs MaskedReplayBuffer (the member masks)"
            )
        if kwargs.get("manual_grad") is False:
            raise ValueError("manual_grad=False: EnsembleDQN runs on the hand-written update only")
        kwargs["replay_buffer_class"] = MaskedReplayBuffer
        self.n_members = int(n_members)
        self.prior_scale = float(prior_scale)
        self.active_member = 0
        """The member that acts in the current training episode."""
        super().__init__(
            policy=policy,
            env=env,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            replay_buffer_kwargs={"n_members": self.n_members, **(replay_buffer_kwargs or {})},
            policy_kwargs={
                **(policy_kwargs or {}),
                "n_members": self.n_members,
                "prior_scale": self.prior_scale,
            },
            manual_grad=True,
            _init_setup_model=False,
            **kwargs,
        )
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.device.type != "cpu":
            # The update gathers each member's batch from the replay storage in CPU memory.
            raise ValueError(f"device={self.device}: EnsembleDQN trains on the CPU only")
        self.active_member = int(np.random.randint(self.n_members))  # noqa: NPY002 (SB3's generator)

    # ----------------------------------------------------------------- acting

    @th.no_grad()
    def member_q_values(self, obs: np.ndarray | th.Tensor) -> th.Tensor:
        """(K, B, n_actions) Q-values of every member for a (B, obs_dim) batch."""
        x = th.as_tensor(obs, dtype=th.float32, device=self.device)
        if x.dim() == 1:
            x = x.unsqueeze(0)
        assert self._engine is not None
        return self._engine.q_values(x)

    @th.no_grad()
    def q_values(self, obs: np.ndarray | th.Tensor) -> th.Tensor:
        """(B, n_actions): the mean over the members, the ensemble's Q for evaluation."""
        return self.member_q_values(obs).mean(dim=0)

    @th.no_grad()
    def greedy_actions(self, obs: np.ndarray | th.Tensor) -> np.ndarray:
        """The acting member's greedy actions for a (B, obs_dim) batch (training)."""
        q = self.member_q_values(obs)[self.active_member]
        return q.argmax(dim=1).cpu().numpy()

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < learning_starts or (
            self.exploration_rate > 0 and np.random.rand() < self.exploration_rate  # noqa: NPY002
        ):
            action = np.array([self.action_space.sample() for _ in range(n_envs)])
            return action, action
        assert self._last_obs is not None
        cached = self._engine.greedy_action(self._last_obs) if self._engine else None
        if cached is not None:
            action = cached[self.active_member]
        else:
            action = self.greedy_actions(self._last_obs)  # type: ignore[arg-type]
        return action, action

    def _store_transition(
        self,
        replay_buffer: Any,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if dones[0]:  # the next step starts an episode: draw the member that drives it
            self.active_member = int(np.random.randint(self.n_members))  # noqa: NPY002

    # ----------------------------------------------------------------- learning

    def engine_batch(self, batch_size: int) -> tuple[TensorBatch, th.Tensor, th.Tensor | None, Any]:
        """The whole storage and (K, B) rows: each member's mini-batch from its mask."""
        buffer = self.replay_buffer
        assert isinstance(buffer, MaskedReplayBuffer)
        return buffer.storage(), buffer.sample_member_indices(batch_size), None, None

    def _sample(self, batch_size: int) -> tuple[TensorBatch, th.Tensor | None, Any]:
        # Only the autograd engine samples this way; the ensemble has none.
        raise ValueError(
            "EnsembleDQN needs the hand-written update (the paper's networks, plain RMSprop)"
        )
