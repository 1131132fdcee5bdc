"""The hand-written Double DQN update: forward and backward passes of the paper's Q-networks.

On one CPU core these nets are small enough that torch's per-op overhead, not arithmetic,
sets the speed (docs/training.md, "Speed"): autograd's graph bookkeeping made a backward pass
of the 3.9k-parameter CNN cost about 450 µs, five times its forward pass.
:func:`q_forward` and :func:`q_backward` compute the same Q-values and gradients with a
fixed, short list of tensor ops (:class:`ManualQNet` binds them to one network).

:class:`FusedUpdate` is the whole update written with them (batch gather, both forwards,
:func:`double_q_target`, the gradient of :func:`huber_loss`, backward, RMSprop) as one pure
function, which runs as it is or through ``torch.compile`` as a few C++ kernels.
:class:`HandWrittenEngine` binds it to a model (flat parameters, RMSprop state, the cached
greedy action): the second of DoubleDQN's two update engines; the first, the reference, is
SB3's autograd with ``torch.optim.RMSprop``, and tests compare the two.

Every function here also takes a leading member axis: K networks' parameters stacked as
(K, *shape), K mini-batches, one batched call (the ensemble of
:mod:`~truck_lanes.agents.ensemble`). Without that axis the same code is the single network's.

Supported: a :class:`~stable_baselines3.dqn.policies.QNetwork` whose features extractor is a
:class:`~truck_lanes.agents.networks.VehicleConvExtractor` or SB3's ``FlattenExtractor``, and
whose head is ``Linear (ReLU Linear)*``. Anything else raises :class:`UnsupportedNet`, and
DoubleDQN falls back to autograd.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn
from torch.nn import functional as F

from truck_lanes.agents.networks import N_EGO, N_VEHICLE_FEATURES, VehicleConvExtractor
from truck_lanes.sim.validation import check_choice

log = logging.getLogger(__name__)

_threshold_backward = th.ops.aten.threshold_backward.default


class UnsupportedNet(TypeError):
    """The Q-network is not one of the shapes ManualQNet knows."""


class Cache(NamedTuple):
    """What the backward pass needs from the forward pass."""

    x: th.Tensor
    conv: tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor] | None
    """(vehicle inputs (N·8, 3), h1 (N·8, F1), h2 (N·8, F2), pooled (N, F2)) for the CNN."""
    acts: list[th.Tensor]
    """The input of each head Linear; entries after the first are post-ReLU."""


class NetSpec(NamedTuple):
    """The shape facts :func:`q_forward` and :func:`q_backward` need besides the parameters."""

    conv: bool
    """The features extractor is a :class:`VehicleConvExtractor` (else a flatten)."""
    n_vehicles: int
    """Vehicles the extractor pools over (0 without it)."""
    n_linears: int
    """Linear layers of the head."""


PRECISIONS = ("fp32", "bf16")
"""``train.precision``: the dtype of the hidden layers' matrix multiplications."""


def _mm(a: th.Tensor, b: th.Tensor, mm_dtype: th.dtype | None) -> th.Tensor:
    """``a @ b``, multiplied in ``mm_dtype`` (None: as they are) and returned as float32.

    In bfloat16 the product accumulates in float32 inside the kernel (oneDNN on AMX) and is
    rounded to bfloat16 once, at its output.
    """
    if a.dim() == 3:  # a member axis in front: one batched multiplication
        if mm_dtype is None:
            return a.bmm(b)
        return a.to(mm_dtype).bmm(b.to(mm_dtype)).float()
    if mm_dtype is None:
        return a.mm(b)
    return a.to(mm_dtype).mm(b.to(mm_dtype)).float()


def _t(a: th.Tensor) -> th.Tensor:
    """The transpose of each matrix (of each member's, with a member axis in front)."""
    return a.transpose(-1, -2)


def _linear(a: th.Tensor, w: th.Tensor, bias: th.Tensor, mm_dtype: th.dtype | None) -> th.Tensor:
    if a.dim() == 3:
        if mm_dtype is None:
            return th.baddbmm(bias.unsqueeze(-2), a, _t(w))
        return _mm(a, _t(w), mm_dtype) + bias.unsqueeze(-2)
    if mm_dtype is None:
        return th.addmm(bias, a, w.t())
    return _mm(a, w.t(), mm_dtype) + bias


def resolve_precision(precision: str) -> th.dtype | None:
    """The matmul dtype for ``train.precision`` on this CPU (None: float32).

    ``"bf16"`` needs the CPU's matrix units (AMX): elsewhere bfloat16 matmuls are emulated
    and slower than float32, so training says so once and runs in float32.

    Raises:
        ValueError: for a precision other than "fp32" or "bf16".
    """
    check_choice("precision", precision, PRECISIONS)
    if precision == "fp32":
        return None
    if not _amx_available():
        global _warned_no_amx
        if not _warned_no_amx:
            log.warning(
                "train.precision=bf16: this CPU has no AMX matrix units for bfloat16; "
                "training runs in float32"
            )
            _warned_no_amx = True
        return None
    return th.bfloat16


_warned_no_amx = False


def _amx_available() -> bool:
    probe = getattr(th.cpu, "_is_amx_tile_supported", None)
    return bool(probe is not None and probe())


def q_forward(
    spec: NetSpec,
    params: Sequence[th.Tensor],
    x: th.Tensor,
    mm_dtype: th.dtype | None = None,
) -> tuple[th.Tensor, Cache]:
    """Q-values of a (N, obs_dim) batch, plus the cache for :func:`q_backward`.

    ``params`` are in ``QNetwork.parameters()`` order (extractor, then head; weight before
    bias). Pure tensor code, so that ``torch.compile`` can trace it.

    With a member axis: parameters of shape (K, *shape) (K networks stacked) and a
    (K, N, obs_dim) batch give (K, N, n_actions), each member's own forward pass; the same
    operations, batched (``bmm`` for ``mm``).

    With ``mm_dtype`` (bfloat16), the matrix multiplications of every layer but the last run
    in that dtype on float32 parameters; biases, activations and the output layer (the
    Q-values, a few columns) stay float32.
    """
    conv = None
    i = 0
    if spec.conv:
        w1, b1, w2, b2 = params[:4]
        i = 4
        lead, n = x.shape[:-2], x.shape[-2]
        v = x[..., N_EGO:].reshape(*lead, n * spec.n_vehicles, N_VEHICLE_FEATURES)
        h1 = _linear(v, w1, b1, mm_dtype).relu_()
        h2 = _linear(h1, w2, b2, mm_dtype).relu_()
        pooled = h2.view(*lead, n, spec.n_vehicles, -1).amax(dim=-2)
        a = th.cat((pooled, x[..., :N_EGO]), dim=-1)
        conv = (v, h1, h2, pooled)
    else:
        a = x
    acts = [a]
    last = spec.n_linears - 1
    for k in range(spec.n_linears):
        dt = mm_dtype if k < last else None
        a = _linear(a, params[i + 2 * k], params[i + 2 * k + 1], dt)
        if k < last:
            a = a.relu_()
            acts.append(a)
    return a, Cache(x, conv, acts)


def q_backward(
    spec: NetSpec,
    params: Sequence[th.Tensor],
    cache: Cache,
    dq: th.Tensor,
    mm_dtype: th.dtype | None = None,
) -> list[th.Tensor]:
    """Gradients of the parameters for dL/dQ = ``dq`` on the first ``len(dq)`` rows.

    Rows of the cached batch after ``len(dq)`` (e.g. the s' half of a fused
    ``cat(s, s')`` forward) get no gradient and cost nothing here. The gradients come in
    ``params`` order, as float32. With a member axis (see :func:`q_forward`), ``dq`` is
    (K, B, n_actions) and each gradient is (K, *shape), member k's from its own rows only.
    ``mm_dtype`` as in :func:`q_forward`: the matrix multiplications of the layers it ran in
    that dtype run in it here too.
    """
    lead, b = dq.shape[:-2], dq.shape[-2]
    i0 = 4 if spec.conv else 0
    grads: list[th.Tensor] = []
    g = dq
    for k in range(spec.n_linears - 1, -1, -1):
        a_in = cache.acts[k][..., :b, :]
        dt = mm_dtype if k < spec.n_linears - 1 else None
        grads.append(g.sum(-2))  # bias
        grads.append(_mm(_t(g), a_in, dt))  # weight
        if k > 0 or spec.conv:
            g = _mm(g, params[i0 + 2 * k], dt)
            if k > 0:
                g = _threshold_backward(g, a_in, 0)
    if spec.conv:
        assert cache.conv is not None
        v, h1, h2, pooled = cache.conv
        w2 = params[2]
        nv = spec.n_vehicles
        f2 = h2.shape[-1]
        rows = b * nv
        # amax's gradient, as autograd defines it: shared equally among tied maxima.
        # (max(dim) with indices would be 7x slower here; ties carry equal inputs, so
        # either choice gives the same parameter gradients.)
        h2b, h1b = h2[..., :rows, :], h1[..., :rows, :]
        winners = (h2b.view(*lead, b, nv, f2) == pooled[..., :b, :].unsqueeze(-2)).to(g.dtype)
        share = g[..., :f2] / winners.sum(-2)
        dh2 = winners.mul_(share.unsqueeze(-2)).view(*lead, rows, f2)
        dh2 = _threshold_backward(dh2, h2b, 0)
        grads.append(dh2.sum(-2))
        grads.append(_mm(_t(dh2), h1b, mm_dtype))
        dh1 = _threshold_backward(_mm(dh2, w2, mm_dtype), h1b, 0)
        grads.append(dh1.sum(-2))
        grads.append(_mm(_t(dh1), v[..., :rows, :], mm_dtype))
    grads.reverse()  # weight before bias, extractor before head: parameters() order
    return grads


class ManualQNet:
    """Forward/backward by hand for one SB3 QNetwork (see the module doc).

    Args:
        q_network: the SB3 ``QNetwork`` (online or target); its parameters are used live.

    Raises:
        UnsupportedNet: for other architectures.
    """

    def __init__(self, q_network: nn.Module) -> None:
        ext = q_network.features_extractor
        if isinstance(ext, VehicleConvExtractor):
            conv, n_vehicles = True, ext.n_vehicles
        elif isinstance(ext, FlattenExtractor):
            conv, n_vehicles = False, 0
        else:
            raise UnsupportedNet(f"features extractor {type(ext).__name__}")
        layers = list(q_network.q_net)  # type: ignore[arg-type]  # an nn.Sequential
        linears = layers[0::2]
        relus = layers[1::2]
        if (
            not linears
            or len(relus) != len(linears) - 1
            or not all(isinstance(m, nn.Linear) for m in linears)
            or not all(isinstance(m, nn.ReLU) for m in relus)
        ):
            raise UnsupportedNet(f"head {q_network.q_net}")
        self.spec = NetSpec(conv, n_vehicles, len(linears))
        # Gradients are returned in the order of q_network.parameters().
        self.params = list(q_network.parameters())

    @th.no_grad()
    def forward(self, x: th.Tensor) -> tuple[th.Tensor, Cache]:
        """Q-values of a (N, obs_dim) batch, plus the cache for :meth:`backward`."""
        return q_forward(self.spec, self.params, x)

    @th.no_grad()
    def q_values(self, x: th.Tensor) -> th.Tensor:
        """Q-values only."""
        return q_forward(self.spec, self.params, x)[0]

    @th.no_grad()
    def backward(self, cache: Cache, dq: th.Tensor) -> list[th.Tensor]:
        """Gradients of the parameters for dL/dQ = ``dq`` (see :func:`q_backward`)."""
        return q_backward(self.spec, self.params, cache, dq)


class FlatParams:
    """The parameters of a module as views of one flat tensor, for one-op optimizer steps.

    The ``nn.Parameter`` objects stay the same (the optimizer and ``state_dict`` see no
    difference); only their storage moves into ``self.flat``: (P,), or (K, P) for parameters
    of shape (K, *shape) with ``members=K`` (K networks stacked; row k is member k's
    parameters, in the order of one network's ``parameters()``).
    """

    def __init__(self, params: Sequence[th.Tensor], members: int | None = None) -> None:
        self.params = list(params)
        self.members = members
        self._lead = () if members is None else (members,)
        self.numel = [p[0].numel() if members is not None else p.numel() for p in params]
        self.flat = th.empty(0)
        self._bind()
        self.square_avg = th.zeros_like(self.flat)

    def _bind(self) -> None:
        self.flat = th.cat([p.detach().reshape(*self._lead, -1) for p in self.params], dim=-1)
        for p, v in zip(self.params, self.views(self.flat), strict=True):
            p.data = v

    def ensure_bound(self) -> None:
        """Re-share storage with the parameters if something (``copy.deepcopy``) split it.

        Without this, updates to ``flat`` would silently stop reaching the parameters.
        """
        if self.params[0].data_ptr() != self.flat.data_ptr():
            self._bind()
            self.square_avg = self.square_avg.clone()

    def views(self, flat: th.Tensor) -> list[th.Tensor]:
        """``flat`` split into tensors shaped like the parameters (views)."""
        return [
            c.view_as(p) for c, p in zip(flat.split(self.numel, dim=-1), self.params, strict=True)
        ]

    def cat(self, tensors: list[th.Tensor]) -> th.Tensor:
        """Parameter-shaped tensors as one flat tensor."""
        return th.cat([t.reshape(*self._lead, -1) for t in tensors], dim=-1)


def bind_rmsprop_state(optimizer: th.optim.Optimizer, flat: FlatParams) -> dict[str, Any] | None:
    """Keep ``torch.optim.RMSprop``'s state as views of ``flat.square_avg``.

    Returns:
        The optimizer's only param group, or None when the optimizer or its settings are
        not plain RMSprop (no momentum, centring, weight decay or maximisation).
    """
    if type(optimizer) is not th.optim.RMSprop or len(optimizer.param_groups) != 1:
        return None
    group = optimizer.param_groups[0]
    if (
        group["momentum"] != 0
        or group["centered"]
        or group["weight_decay"] != 0
        or group["maximize"]
    ):
        return None
    state = optimizer.state
    st0 = state.get(flat.params[0])
    sq = flat.square_avg
    if st0 is None or "square_avg" not in st0:
        sq.zero_()
        for p, v in zip(flat.params, flat.views(sq), strict=True):
            state[p] = {"step": th.tensor(0.0), "square_avg": v}
    elif st0["square_avg"].data_ptr() != sq.data_ptr():
        # The state was replaced (load_state_dict): move it into the flat tensor.
        sq.copy_(flat.cat([state[p]["square_avg"] for p in flat.params]))
        for p, v in zip(flat.params, flat.views(sq), strict=True):
            state[p] = {"step": state[p]["step"], "square_avg": v}
    return group


def double_q_target(
    rewards: th.Tensor,
    dones: th.Tensor,
    gamma: float,
    next_q_online: th.Tensor,
    next_q_target: th.Tensor,
) -> th.Tensor:
    """The Double DQN target (van Hasselt et al. 2016; paper Eq. 3).

    ``y = r + γ·(1 − done)·Q_target(s', argmax_a Q_online(s', a))``. Both update engines
    (SB3's autograd in :class:`~truck_lanes.agents.dqn.DoubleDQN` and :class:`FusedUpdate`)
    call this one function.

    Every shape may carry a member axis in front, (K, B, …): each member's own targets.

    Args:
        rewards: (B, 1).
        dones: (B, 1), 1 for terminal transitions.
        gamma: discount γ.
        next_q_online: (B, n_actions) online-net Q-values at s' (selects the action).
        next_q_target: (B, n_actions) target-net Q-values at s' (evaluates it).

    Returns:
        (B, 1) targets, without gradient.
    """
    best = next_q_online.argmax(dim=-1, keepdim=True)
    next_q = next_q_target.gather(-1, best)
    return (rewards + gamma * (1.0 - dones) * next_q).detach()


def huber_loss(q_taken: th.Tensor, target: th.Tensor, weights: th.Tensor | None) -> th.Tensor:
    """The mean Huber loss (δ = 1) of ``q_taken`` against ``target``, weighted per sample.

    Huber with δ = 1 is the paper's clipping of the TD error to [−1, 1].

    Args:
        q_taken: (B, 1) Q(s, a) of the actions taken.
        target: (B, 1) targets.
        weights: (B,) importance-sampling weights ``w``, or None (uniform replay): the loss is
            ``mean_i(w_i·Huber(δ_i))``, and exactly SB3's ``smooth_l1_loss`` without weights.

    With a member axis ((K, B, 1) Q-values and targets, (K, B) weights), the (K,) losses of
    the members, each the mean over its own mini-batch.
    """
    if q_taken.dim() == 3:  # a member axis in front: each member's own mean, (K,)
        per_sample = F.smooth_l1_loss(q_taken, target, beta=1.0, reduction="none")
        if weights is not None:
            per_sample = weights.unsqueeze(-1) * per_sample
        return per_sample.mean(dim=(-2, -1))
    if weights is None:
        return F.smooth_l1_loss(q_taken, target, beta=1.0)
    per_sample = F.smooth_l1_loss(q_taken, target, beta=1.0, reduction="none")
    return (weights.view(-1, 1) * per_sample).mean()


class FusedUpdate:
    """One whole Double DQN update as a single function, optionally ``torch.compile``-d.

    Gathers the mini-batch from the replay storage, runs the online forward over
    ``cat(s, s')`` and the target forward over s', forms the Double DQN target
    (:func:`double_q_target`) and the gradient of the (weighted) mean Huber loss
    (:func:`huber_loss`), back-propagates by hand, optionally clips the gradient norm, and
    applies torch's RMSprop update in place on the flat parameters and averages. Uncompiled,
    this is the hand-written update; compiled, its 80 or so small tensor ops run as a few
    fused C++ kernels around the matrix multiplications, which removes most of torch's per-op
    overhead (docs/training.md, "Speed"). Tests compare both with SB3's autograd update.

    Args:
        spec: the network's shape facts.
        shapes: parameter shapes in ``parameters()`` order.
        gamma: discount γ.
        alpha: RMSprop decay ρ.
        eps: RMSprop ε (outside the root).
        max_grad_norm: gradient-norm clipping; None = none.
        compile: ``torch.compile`` the update (needs a C++ compiler at run time).
        mm_dtype: the hidden layers' matmul dtype (``torch.bfloat16``), see
            :func:`q_forward`; None = float32. Parameters, RMSprop state, the target and
            the loss stay float32 either way.
        prior_scale: β of randomized prior functions (Osband et al. 2018): with a prior
            network's flat parameters passed to the call, Q = f + β·p, where only f is
            trained. Unused without them.

    With a member axis (K networks stacked: flat tensors (K, P), indices (K, B)), one call
    updates all K members at once, each on its own mini-batch, with its own target network,
    RMSprop averages and prior: the same operations, batched. Without it (flat tensors (P,),
    indices (B,)), it is the single network's update of :class:`~truck_lanes.agents.dqn.DoubleDQN`.
    """

    def __init__(
        self,
        spec: NetSpec,
        shapes: Sequence[tuple[int, ...]],
        *,
        gamma: float,
        alpha: float,
        eps: float,
        max_grad_norm: float | None,
        compile: bool,
        mm_dtype: th.dtype | None = None,
        prior_scale: float = 0.0,
    ) -> None:
        self.spec = spec
        self.mm_dtype = mm_dtype
        self.prior_scale = float(prior_scale)
        self.shapes = [tuple(s) for s in shapes]
        self.numel = [int(math.prod(s)) for s in self.shapes]
        self._view_cache: dict[tuple[int, tuple[int, ...]], list[th.Tensor]] = {}
        self.gamma, self.alpha, self.eps = float(gamma), float(alpha), float(eps)
        self.max_grad_norm = max_grad_norm
        self.compile_requested = compile
        self.compiled = compile
        """Whether updates run compiled (False after a failed compile)."""
        # cpp_wrapper: the compiled graph's glue code in C++ rather than Python, which is
        # most of the remaining cost for tensors this small.
        self._fn = (
            th.compile(self._update, fullgraph=True, dynamic=False, options={"cpp_wrapper": True})
            if compile
            else None
        )

    def _compile_failed(self, exc: Exception) -> None:
        log.warning(
            "torch.compile of the DQN update failed (%s: %s); training goes on uncompiled, "
            "with the same results, only slower",
            type(exc).__name__,
            str(exc).splitlines()[0] if str(exc) else "",
        )
        self._fn = None
        self.compiled = False

    def key(self) -> tuple[float, float, float, float | None, bool, th.dtype | None, float]:
        """The settings baked into the update (a change needs a new FusedUpdate)."""
        return (
            self.gamma,
            self.alpha,
            self.eps,
            self.max_grad_norm,
            self.compile_requested,
            self.mm_dtype,
            self.prior_scale,
        )

    def __getstate__(self) -> dict[str, Any]:
        # A copy (copy.deepcopy of a model) gets no views of the original's tensors.
        return {**self.__dict__, "_view_cache": {}}

    def _views(self, flat: th.Tensor) -> list[th.Tensor]:
        # Uncompiled, the per-parameter views are made once per flat tensor: rebuilding them
        # is about 40 tensor ops per update, a cost the compiled update does not have (its
        # trace takes the fresh views, so the cache is never used inside it).
        if th.compiler.is_compiling():
            return self._make_views(flat)
        key = (flat.data_ptr(), tuple(flat.shape))
        cached = self._view_cache.get(key)
        if cached is None:
            # The views keep their storage alive, so no other tensor can reuse this address
            # while the entry exists; a flat tensor replaced (e.g. after a load) gets new ones.
            if len(self._view_cache) >= 4:
                self._view_cache.clear()
            cached = self._view_cache[key] = self._make_views(flat)
        return cached

    def _make_views(self, flat: th.Tensor) -> list[th.Tensor]:
        out, offset = [], 0
        lead = flat.shape[:-1]  # (K,) with a member axis
        for shape, n in zip(self.shapes, self.numel, strict=True):
            out.append(flat[..., offset : offset + n].view(*lead, *shape))
            offset += n
        return out

    def _update(
        self,
        flat: th.Tensor,
        square_avg: th.Tensor,
        target_flat: th.Tensor,
        storage: Sequence[th.Tensor],
        idx: th.Tensor,
        weights: th.Tensor | None,
        lr: th.Tensor,
        steps: Sequence[th.Tensor],
        act_obs: th.Tensor | None,
        prior_flat: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        obs_all, act_all, next_obs_all, done_all, rew_all = storage
        if idx.dim() == 2:  # (K, B): member k's mini-batch in row k
            rows = idx.reshape(-1)
            obs, actions, next_obs, dones, rewards = (
                t.index_select(0, rows).view(*idx.shape, -1)
                for t in (obs_all, act_all, next_obs_all, done_all, rew_all)
            )
        else:
            obs = obs_all.index_select(0, idx)
            actions = act_all.index_select(0, idx)
            next_obs = next_obs_all.index_select(0, idx)
            dones = done_all.index_select(0, idx)
            rewards = rew_all.index_select(0, idx)
        b = obs.shape[-2]
        params = self._views(flat)
        # One online forward over cat(s, s'); the backward pass only touches the s rows.
        mm = self.mm_dtype
        both = th.cat((obs, next_obs), dim=-2)
        q_all, cache = q_forward(self.spec, params, both, mm)
        next_q_target = q_forward(self.spec, self._views(target_flat), next_obs, mm)[0]
        if prior_flat is not None:
            # Q = f + β·p: the prior shifts every Q-value, online and target alike, and
            # gets no gradient (dL/df = dL/dQ).
            prior = self.prior_scale * q_forward(self.spec, self._views(prior_flat), both)[0]
            q_all = q_all + prior
            next_q_target = next_q_target + prior[..., b:, :]
        q, next_q_online = q_all[..., :b, :], q_all[..., b:, :]
        target = double_q_target(rewards, dones, self.gamma, next_q_online, next_q_target)
        q_taken = q.gather(-1, actions)
        td = q_taken - target
        # d(mean_i w_i·Huber_δ=1(td_i))/dq = w·clip(td, −1, 1) / B: the paper's error clipping.
        clipped = td.clamp(-1.0, 1.0)
        if weights is not None:
            clipped = weights.unsqueeze(-1) * clipped
        dq = th.zeros_like(q).scatter(-1, actions, clipped / b)
        lead = flat.shape[:-1]
        grads = q_backward(self.spec, params, cache, dq, mm)
        grad = th.cat([g.reshape(*lead, -1) for g in grads], dim=-1)
        if self.max_grad_norm is not None:  # SB3's clip_grad_norm_ rule, per member
            norm = grad.norm(dim=-1, keepdim=True)
            grad = grad * (self.max_grad_norm / (norm + 1e-6)).clamp(max=1.0)
        if th.compiler.is_compiling():
            # Compiled, these become one fused pass over the parameters.
            square_avg.mul_(self.alpha).add_(grad * grad * (1.0 - self.alpha))
            flat.sub_(lr * grad / (square_avg.sqrt() + self.eps))
        else:
            # Uncompiled, each op is its own pass over all parameters and its own temporary;
            # torch's fused forms (as in torch.optim.RMSprop) make five passes instead of nine.
            square_avg.mul_(self.alpha).addcmul_(grad, grad, value=1.0 - self.alpha)
            flat.addcdiv_(grad, square_avg.sqrt().add_(self.eps), value=-float(lr))
        for step in steps:
            step.add_(1.0)
        loss = huber_loss(q_taken, target, weights)
        action = None if act_obs is None else self._greedy(flat, act_obs, prior_flat)
        return loss, td.abs().squeeze(-1), action

    def _greedy(
        self, flat: th.Tensor, obs: th.Tensor, prior_flat: th.Tensor | None = None
    ) -> th.Tensor:
        # Float32 even with a bfloat16 mm_dtype: the action is the master weights' (what
        # greedy_actions and the evaluation compute), and it reads the updated parameters
        # once instead of recomputing their RMSprop update for a bfloat16 copy.
        if flat.dim() == 2:  # every member's greedy action on the same observations
            obs = obs.expand(flat.shape[0], *obs.shape)
        q = q_forward(self.spec, self._views(flat), obs)[0]
        if prior_flat is not None:
            q = q + self.prior_scale * q_forward(self.spec, self._views(prior_flat), obs)[0]
        return q.argmax(dim=-1)

    @th.no_grad()
    def __call__(
        self,
        flat: th.Tensor,
        square_avg: th.Tensor,
        target_flat: th.Tensor,
        storage: Sequence[th.Tensor],
        idx: th.Tensor,
        weights: th.Tensor | None,
        lr: th.Tensor,
        steps: Sequence[th.Tensor],
        act_obs: th.Tensor | None,
        prior_flat: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """Do one update in place on ``flat``, ``square_avg`` and RMSprop's ``steps``.

        Args:
            flat: the online net's flat parameters.
            square_avg: RMSprop's flat running average of squared gradients.
            target_flat: the target net's flat parameters.
            storage: (observations, actions, next observations, dones, rewards), one row per
                transition: the whole replay storage (``PaperReplayBuffer.storage``) or an
                already sampled mini-batch.
            idx: (B,) rows of ``storage`` that form the mini-batch.
            weights: (B,) importance-sampling weights of the rows (prioritized replay), or
                None (uniform replay).
            lr: 0-d learning rate.
            steps: RMSprop's per-parameter step counters.
            act_obs: (n, obs_dim) observations to act on after the update, or None.
            prior_flat: the fixed prior networks' flat parameters (randomized priors,
                shaped like ``flat``), or None.

        With a member axis, ``flat``, ``square_avg``, ``target_flat`` and ``prior_flat`` are
        (K, P), ``idx`` is (K, B) and ``weights`` (K, B); the loss and |δ| come per member,
        (K,) and (K, B), and the greedy actions (K, n).

        Returns:
            The mini-batch's (weighted) mean Huber loss, before the update; the per-sample
            |δ| = |y − Q(s, a)| (B,), before the update, for a priority update; and the
            greedy actions (n,) for ``act_obs`` of the updated net (None without
            ``act_obs``): the next env step's action. Compiled, one call costs less than a
            separate forward pass; uncompiled it does not, and the caller passes None so that
            an exploring step (ε ≈ 1 early in a run) computes no greedy action at all.
        """
        args = (
            flat,
            square_avg,
            target_flat,
            storage,
            idx,
            weights,
            lr,
            steps,
            act_obs,
            prior_flat,
        )
        if self._fn is not None:
            try:
                return self._fn(*args)
            except Exception as exc:  # any compiler failure: run uncompiled
                self._compile_failed(exc)
        return self._update(*args)


_NO_LOSS = th.zeros(())
"""What :meth:`HandWrittenEngine.update` returns for zero steps."""


class HandWrittenEngine:
    """The hand-written update, bound to one model's networks and optimizer.

    It owns the wiring that :class:`FusedUpdate` needs around it: the online, target (and
    prior) parameters as views of flat tensors (:class:`FlatParams`), torch RMSprop's state
    kept in the flat layout (:func:`bind_rmsprop_state`), the :class:`FusedUpdate` built for
    the model's settings, and the greedy action that a compiled update returns for the next
    env step. Its interface is small:

    * :meth:`bind`: the engine for a model's networks, or None where it does not apply;
    * :meth:`ready`: whether it applies to the optimizer as it is now (plain RMSprop);
    * :meth:`update`: ``n`` updates, returning the last loss and |δ|;
    * :meth:`greedy_action`: the cached greedy action for an observation, if still valid.

    A network with ``n_members`` (K networks stacked on a leading axis, see
    :class:`~truck_lanes.agents.ensemble.EnsembleQNet`) is updated as K members in one
    call; any other network must be one :class:`ManualQNet` supports.

    Args:
        q_net: the online network (parameters used live).
        q_net_target: the target network, of the same shapes.
        prior: fixed prior networks of the same shapes (randomized priors), or None.
        prior_scale: β, the prior's weight in Q = f + β·p.

    Raises:
        UnsupportedNet: for networks the hand-written passes do not cover.
    """

    def __init__(
        self,
        q_net: nn.Module,
        q_net_target: nn.Module,
        prior: nn.Module | None = None,
        prior_scale: float = 0.0,
    ) -> None:
        members: int | None = getattr(q_net, "n_members", None)
        if members is None:
            online = ManualQNet(q_net)
            ManualQNet(q_net_target)
            self.spec = online.spec
            params = online.params
        else:
            self.spec = getattr(q_net, "spec")  # noqa: B009 (an EnsembleQNet, duck-typed)
            params = list(q_net.parameters())
        self.members = members
        self.flat = FlatParams(params, members)
        self.target = FlatParams(list(q_net_target.parameters()), members)
        self.prior = None if prior is None else FlatParams(list(prior.parameters()), members)
        self.prior_scale = float(prior_scale) if prior is not None else 0.0
        self.fused: FusedUpdate | None = None
        """The update for the model's current settings (built by :meth:`ready`)."""
        self._next_greedy: tuple[Any, Any, int] | None = None

    @classmethod
    def bind(cls, model: Any, required: bool | None = None) -> HandWrittenEngine | None:
        """The engine for ``model``'s networks, or None where it does not apply.

        Args:
            model: a DoubleDQN (its ``q_net``, ``q_net_target``; an ensemble's ``policy``
                adds ``prior`` and ``prior_scale``).
            required: DoubleDQN's ``manual_grad``: False = never, True = raise for an
                unsupported network, None = where it applies.
        """
        if required is False:
            return None
        prior = getattr(model.policy, "prior", None)
        try:
            return cls(
                model.q_net,
                model.q_net_target,
                prior,
                float(getattr(model.policy, "prior_scale", 0.0)),
            )
        except UnsupportedNet:
            if required:
                raise
            return None

    def ready(self, model: Any) -> bool:
        """Whether the engine applies to ``model``'s optimizer now; (re)builds the update.

        It applies with plain RMSprop; the update runs compiled with ``model.compile_update``
        on a CPU device, with the matmul precision of ``model.precision``.
        """
        # First re-share storage (after copy.deepcopy), then bind the optimizer state to it.
        for flat in (self.flat, self.target, self.prior):
            if flat is not None:
                flat.ensure_bound()
        group = bind_rmsprop_state(model.policy.optimizer, self.flat)
        if group is None:
            return False
        compile = bool(getattr(model, "compile_update", False)) and model.device.type == "cpu"
        # Models saved before train.precision existed have no attribute: float32.
        mm_dtype = resolve_precision(getattr(model, "precision", "fp32"))
        key = (
            model.gamma,
            float(group["alpha"]),
            float(group["eps"]),
            model.max_grad_norm,
            compile,
            mm_dtype,
            self.prior_scale,
        )
        if self.fused is None or self.fused.key() != key:
            self.fused = FusedUpdate(
                self.spec,
                [tuple(p.shape[1:] if self.members else p.shape) for p in self.flat.params],
                gamma=key[0],
                alpha=key[1],
                eps=key[2],
                max_grad_norm=key[3],
                compile=compile,
                mm_dtype=mm_dtype,
                prior_scale=self.prior_scale,
            )
        return True

    @property
    def compiled(self) -> bool:
        """Whether updates run compiled (False before :meth:`ready` and after a failed compile)."""
        return self.fused is not None and self.fused.compiled

    def version(self) -> int:
        """Grows with every in-place change of the online parameters or their flat storage.

        (A parameter whose ``.data`` is a view of the flat tensor keeps its own version
        counter, so both are summed.)
        """
        return self.flat.flat._version + sum(p._version for p in self.flat.params)

    @th.no_grad()
    def q_values(self, x: th.Tensor) -> th.Tensor:
        """Q-values of a (B, obs_dim) batch: (B, n_actions), or (K, B, n_actions) per member."""
        if self.members is not None:
            x = x.expand(self.members, *x.shape)
        q = q_forward(self.spec, self.flat.params, x)[0]
        if self.prior is not None:
            q = q + self.prior_scale * q_forward(self.spec, self.prior.params, x)[0]
        return q

    def update(
        self, model: Any, gradient_steps: int, batch_size: int
    ) -> tuple[th.Tensor, th.Tensor]:
        """``gradient_steps`` updates of ``model``; the last loss and |δ| (per member).

        Call :meth:`ready` first. Mini-batches come from ``model.engine_batch(batch_size)``:
        (storage, rows (B,) or (K, B), importance weights or None, buffer indices); a batch
        with weights hands its |δ| to ``model.replay_buffer.update_priorities``. The model's
        ``_last_obs`` is the observation the greedy action is computed for.
        """
        fused = self.fused
        assert fused is not None, "call ready() first"
        optimizer = model.policy.optimizer
        flat, target = self.flat, self.target
        prior = None if self.prior is None else self.prior.flat
        lr = th.tensor(optimizer.param_groups[0]["lr"], dtype=th.float32)
        steps = [optimizer.state[p]["step"] for p in flat.params]
        last_obs = model._last_obs
        obs_dim = int(model.observation_space.shape[0])
        # The next step's greedy action comes with the update only where that is cheaper
        # than a separate forward on demand: compiled. Uncompiled, the model computes it when
        # an exploiting step needs it.
        act_obs = None
        if fused.compiled:
            act_obs = (
                th.as_tensor(last_obs, dtype=th.float32, device=model.device)
                if isinstance(last_obs, np.ndarray) and last_obs.shape == (1, obs_dim)
                else th.zeros((1, obs_dim), device=model.device)
            )
        loss = td_abs = _NO_LOSS
        action = None
        for _ in range(gradient_steps):
            storage, idx, weights, indices = model.engine_batch(batch_size)
            loss, td_abs, action = fused(
                flat.flat, flat.square_avg, target.flat, storage, idx, weights, lr, steps,
                act_obs, prior,
            )  # fmt: skip
            if weights is not None:
                model.replay_buffer.update_priorities(indices, td_abs)
        # The greedy action for the next step, valid while neither the observation nor the
        # parameters change.
        self._next_greedy = (
            None if action is None else (last_obs, action.cpu().numpy(), self.version())
        )
        return loss, td_abs

    def greedy_action(self, obs: Any) -> np.ndarray | None:
        """The greedy action(s) the last update computed for ``obs``, if still valid.

        Valid for the very observation object the update saw and parameters unchanged since;
        (n,) actions, or (K, n) with a member axis. None otherwise.
        """
        cached = self._next_greedy
        if cached is not None and cached[0] is obs and cached[2] == self.version():
            return cached[1]
        return None
