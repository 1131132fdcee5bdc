"""The hand-written Double DQN update: forward and backward passes of the paper's Q-networks.

On one CPU core these nets are small enough that torch's per-op overhead, not arithmetic,
sets the speed (docs/training.md, "Speed"): autograd's graph bookkeeping made a backward pass
of the 3.9k-parameter CNN cost about 450 µs, five times its forward pass.
:func:`q_forward` and :func:`q_backward` compute the same Q-values and gradients with a
fixed, short list of tensor ops (:class:`ManualQNet` binds them to one network).

:class:`FusedUpdate` is the whole update written with them (batch gather, both forwards,
:func:`double_q_target`, the gradient of :func:`huber_loss`, backward, RMSprop) as one pure
function, which runs as it is or through ``torch.compile`` as a few C++ kernels. It is the
second of DoubleDQN's two update engines; the first, the reference, is SB3's autograd with
``torch.optim.RMSprop``, and tests compare the two.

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
    if mm_dtype is None:
        return a.mm(b)
    return a.to(mm_dtype).mm(b.to(mm_dtype)).float()


def _linear(a: th.Tensor, w: th.Tensor, bias: th.Tensor, mm_dtype: th.dtype | None) -> th.Tensor:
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

    With ``mm_dtype`` (bfloat16), the matrix multiplications of every layer but the last run
    in that dtype on float32 parameters; biases, activations and the output layer (the
    Q-values, a few columns) stay float32.
    """
    conv = None
    i = 0
    if spec.conv:
        w1, b1, w2, b2 = params[:4]
        i = 4
        n = x.shape[0]
        v = x[:, N_EGO:].reshape(n * spec.n_vehicles, N_VEHICLE_FEATURES)
        h1 = _linear(v, w1, b1, mm_dtype).relu_()
        h2 = _linear(h1, w2, b2, mm_dtype).relu_()
        pooled = h2.view(n, spec.n_vehicles, -1).amax(dim=1)
        a = th.cat((pooled, x[:, :N_EGO]), dim=1)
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
    ``params`` order, as float32. ``mm_dtype`` as in :func:`q_forward`: the matrix
    multiplications of the layers it ran in that dtype run in it here too.
    """
    b = dq.shape[0]
    i0 = 4 if spec.conv else 0
    grads: list[th.Tensor] = []
    g = dq
    for k in range(spec.n_linears - 1, -1, -1):
        a_in = cache.acts[k][:b]
        dt = mm_dtype if k < spec.n_linears - 1 else None
        grads.append(g.sum(0))  # bias
        grads.append(_mm(g.t(), a_in, dt))  # weight
        if k > 0 or spec.conv:
            g = _mm(g, params[i0 + 2 * k], dt)
            if k > 0:
                g = _threshold_backward(g, a_in, 0)
    if spec.conv:
        assert cache.conv is not None
        v, h1, h2, pooled = cache.conv
        w2 = params[2]
        nv = spec.n_vehicles
        f2 = h2.shape[1]
        # amax's gradient, as autograd defines it: shared equally among tied maxima.
        # (max(dim) with indices would be 7x slower here; ties carry equal inputs, so
        # either choice gives the same parameter gradients.)
        winners = (h2[: b * nv].view(b, nv, f2) == pooled[:b].unsqueeze(1)).to(g.dtype)
        share = g[:, :f2] / winners.sum(1)
        dh2 = winners.mul_(share.unsqueeze(1)).view(b * nv, f2)
        dh2 = _threshold_backward(dh2, h2[: b * nv], 0)
        grads.append(dh2.sum(0))
        grads.append(_mm(dh2.t(), h1[: b * nv], mm_dtype))
        dh1 = _threshold_backward(_mm(dh2, w2, mm_dtype), h1[: b * nv], 0)
        grads.append(dh1.sum(0))
        grads.append(_mm(dh1.t(), v[: b * nv], mm_dtype))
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
    difference); only their storage moves into ``self.flat``.
    """

    def __init__(self, params: Sequence[th.Tensor]) -> None:
        self.params = list(params)
        self.numel = [p.numel() for p in params]
        self.flat = th.empty(0)
        self._bind()
        self.square_avg = th.zeros_like(self.flat)

    def _bind(self) -> None:
        self.flat = th.cat([p.detach().reshape(-1) for p in self.params])
        offset = 0
        for p, n in zip(self.params, self.numel, strict=True):
            p.data = self.flat[offset : offset + n].view_as(p)
            offset += n

    def ensure_bound(self) -> None:
        """Re-share storage with the parameters if something (``copy.deepcopy``) split it.

        Without this, updates to ``flat`` would silently stop reaching the parameters.
        """
        if self.params[0].data_ptr() != self.flat.data_ptr():
            self._bind()
            self.square_avg = self.square_avg.clone()

    def views(self, flat: th.Tensor) -> list[th.Tensor]:
        """``flat`` split into tensors shaped like the parameters (views)."""
        return [c.view_as(p) for c, p in zip(flat.split(self.numel), self.params, strict=True)]

    def cat(self, tensors: list[th.Tensor]) -> th.Tensor:
        """Parameter-shaped tensors as one flat tensor."""
        return th.cat([t.reshape(-1) for t in tensors])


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

    Args:
        rewards: (B, 1).
        dones: (B, 1), 1 for terminal transitions.
        gamma: discount γ.
        next_q_online: (B, n_actions) online-net Q-values at s' (selects the action).
        next_q_target: (B, n_actions) target-net Q-values at s' (evaluates it).

    Returns:
        (B, 1) targets, without gradient.
    """
    best = next_q_online.argmax(dim=1, keepdim=True)
    next_q = next_q_target.gather(1, best)
    return (rewards + gamma * (1.0 - dones) * next_q).detach()


def huber_loss(q_taken: th.Tensor, target: th.Tensor, weights: th.Tensor | None) -> th.Tensor:
    """The mean Huber loss (δ = 1) of ``q_taken`` against ``target``, weighted per sample.

    Huber with δ = 1 is the paper's clipping of the TD error to [−1, 1].

    Args:
        q_taken: (B, 1) Q(s, a) of the actions taken.
        target: (B, 1) targets.
        weights: (B,) importance-sampling weights ``w``, or None (uniform replay): the loss is
            ``mean_i(w_i·Huber(δ_i))``, and exactly SB3's ``smooth_l1_loss`` without weights.
    """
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
    ) -> None:
        self.spec = spec
        self.mm_dtype = mm_dtype
        self.shapes = [tuple(s) for s in shapes]
        self.numel = [int(math.prod(s)) for s in self.shapes]
        self._view_cache: dict[tuple[int, int], list[th.Tensor]] = {}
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

    def key(self) -> tuple[float, float, float, float | None, bool, th.dtype | None]:
        """The settings baked into the update (a change needs a new FusedUpdate)."""
        return (
            self.gamma,
            self.alpha,
            self.eps,
            self.max_grad_norm,
            self.compile_requested,
            self.mm_dtype,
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
        key = (flat.data_ptr(), flat.numel())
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
        for shape, n in zip(self.shapes, self.numel, strict=True):
            out.append(flat[offset : offset + n].view(shape))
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
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        obs_all, act_all, next_obs_all, done_all, rew_all = storage
        obs = obs_all.index_select(0, idx)
        actions = act_all.index_select(0, idx)
        next_obs = next_obs_all.index_select(0, idx)
        dones = done_all.index_select(0, idx)
        rewards = rew_all.index_select(0, idx)
        b = obs.shape[0]
        params = self._views(flat)
        # One online forward over cat(s, s'); the backward pass only touches the s rows.
        mm = self.mm_dtype
        q_all, cache = q_forward(self.spec, params, th.cat((obs, next_obs)), mm)
        q, next_q_online = q_all[:b], q_all[b:]
        next_q_target = q_forward(self.spec, self._views(target_flat), next_obs, mm)[0]
        target = double_q_target(rewards, dones, self.gamma, next_q_online, next_q_target)
        q_taken = q.gather(1, actions)
        td = q_taken - target
        # d(mean_i w_i·Huber_δ=1(td_i))/dq = w·clip(td, −1, 1) / B: the paper's error clipping.
        clipped = td.clamp(-1.0, 1.0)
        if weights is not None:
            clipped = weights.view(-1, 1) * clipped
        dq = th.zeros_like(q).scatter(1, actions, clipped / b)
        grad = th.cat([g.reshape(-1) for g in q_backward(self.spec, params, cache, dq, mm)])
        if self.max_grad_norm is not None:  # SB3's clip_grad_norm_ rule
            grad = grad * (self.max_grad_norm / (grad.norm() + 1e-6)).clamp(max=1.0)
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
        action = None if act_obs is None else self._greedy(flat, act_obs)
        return loss, td.abs().view(-1), action

    def _greedy(self, flat: th.Tensor, obs: th.Tensor) -> th.Tensor:
        # Float32 even with a bfloat16 mm_dtype: the action is the master weights' (what
        # greedy_actions and the evaluation compute), and it reads the updated parameters
        # once instead of recomputing their RMSprop update for a bfloat16 copy.
        return q_forward(self.spec, self._views(flat), obs)[0].argmax(dim=1)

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

        Returns:
            The mini-batch's (weighted) mean Huber loss, before the update; the per-sample
            |δ| = |y − Q(s, a)| (B,), before the update, for a priority update; and the
            greedy actions (n,) for ``act_obs`` of the updated net (None without
            ``act_obs``): the next env step's action. Compiled, one call costs less than a
            separate forward pass; uncompiled it does not, and the caller passes None so that
            an exploring step (ε ≈ 1 early in a run) computes no greedy action at all.
        """
        args = (flat, square_avg, target_flat, storage, idx, weights, lr, steps, act_obs)
        if self._fn is not None:
            try:
                return self._fn(*args)
            except Exception as exc:  # any compiler failure: run uncompiled
                self._compile_failed(exc)
        return self._update(*args)
