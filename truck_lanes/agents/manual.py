"""Hand-written forward and backward passes of the paper's two Q-networks.

On one CPU core these nets are small enough that torch's per-op overhead, not arithmetic,
sets the speed (SPEC §9): autograd's graph bookkeeping made a backward pass of the 3.9k-
parameter CNN cost about 450 µs, five times its forward pass. :class:`ManualQNet` computes
the same gradients with a fixed, short list of tensor ops, and :func:`rmsprop_step` applies
torch's RMSprop update with four ``_foreach`` calls on the optimizer's own state. Both are the
same mathematics as autograd plus ``torch.optim.RMSprop``; tests compare them to those.

Supported: a :class:`~stable_baselines3.dqn.policies.QNetwork` whose features extractor is a
:class:`~truck_lanes.agents.networks.VehicleConvExtractor` or SB3's ``FlattenExtractor``, and
whose head is ``Linear (ReLU Linear)*``. Anything else raises :class:`UnsupportedNet`, and
DoubleDQN falls back to autograd.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch as th
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from truck_lanes.agents.networks import N_EGO, N_VEHICLE_FEATURES, VehicleConvExtractor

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
            self.conv: tuple[nn.Linear, nn.Linear] | None = (ext.conv1, ext.conv2)
            self.n_vehicles = ext.n_vehicles
        elif isinstance(ext, FlattenExtractor):
            self.conv = None
            self.n_vehicles = 0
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
        self.linears: list[nn.Linear] = linears
        # Gradients are returned in the order of q_network.parameters().
        self.params = list(q_network.parameters())

    # ----------------------------------------------------------------- forward

    @th.no_grad()
    def forward(self, x: th.Tensor) -> tuple[th.Tensor, Cache]:
        """Q-values of a (N, obs_dim) batch, plus the cache for :meth:`backward`."""
        conv = None
        if self.conv is not None:
            c1, c2 = self.conv
            n = x.shape[0]
            v = x[:, N_EGO:].reshape(n * self.n_vehicles, N_VEHICLE_FEATURES)
            h1 = th.addmm(c1.bias, v, c1.weight.t()).relu_()
            h2 = th.addmm(c2.bias, h1, c2.weight.t()).relu_()
            pooled = h2.view(n, self.n_vehicles, -1).amax(dim=1)
            a = th.cat((pooled, x[:, :N_EGO]), dim=1)
            conv = (v, h1, h2, pooled)
        else:
            a = x
        acts = [a]
        last = len(self.linears) - 1
        for i, lin in enumerate(self.linears):
            a = th.addmm(lin.bias, a, lin.weight.t())
            if i < last:
                a = a.relu_()
                acts.append(a)
        return a, Cache(x, conv, acts)

    @th.no_grad()
    def q_values(self, x: th.Tensor) -> th.Tensor:
        """Q-values only."""
        return self.forward(x)[0]

    # ----------------------------------------------------------------- backward

    @th.no_grad()
    def backward(self, cache: Cache, dq: th.Tensor) -> list[th.Tensor]:
        """Gradients of the parameters for dL/dQ = ``dq`` on the first ``len(dq)`` rows.

        Rows of the cached batch after ``len(dq)`` (e.g. the s' half of a fused
        ``cat(s, s')`` forward) get no gradient and cost nothing here.
        """
        b = dq.shape[0]
        grads: list[th.Tensor] = []
        g = dq
        for i in range(len(self.linears) - 1, -1, -1):
            a_in = cache.acts[i][:b]
            grads.append(g.sum(0))  # bias
            grads.append(g.t().mm(a_in))  # weight
            if i > 0 or self.conv is not None:
                g = g.mm(self.linears[i].weight)
                if i > 0:
                    g = _threshold_backward(g, a_in, 0)
        if self.conv is not None:
            assert cache.conv is not None
            v, h1, h2, pooled = cache.conv
            c2 = self.conv[1]
            k = self.n_vehicles
            f2 = h2.shape[1]
            # amax's gradient, as autograd defines it: shared equally among tied maxima.
            # (max(dim) with indices would be 7x slower here; ties carry equal inputs, so
            # either choice gives the same parameter gradients.)
            winners = (h2[: b * k].view(b, k, f2) == pooled[:b].unsqueeze(1)).to(g.dtype)
            share = g[:, :f2] / winners.sum(1)
            dh2 = winners.mul_(share.unsqueeze(1)).view(b * k, f2)
            dh2 = _threshold_backward(dh2, h2[: b * k], 0)
            grads.append(dh2.sum(0))
            grads.append(dh2.t().mm(h1[: b * k]))
            dh1 = _threshold_backward(dh2.mm(c2.weight), h1[: b * k], 0)
            grads.append(dh1.sum(0))
            grads.append(dh1.t().mm(v[: b * k]))
        grads.reverse()  # weight before bias, extractor before head: parameters() order
        return grads


class FlatParams:
    """The parameters of a module as views of one flat tensor, for one-op optimizer steps.

    The ``nn.Parameter`` objects stay the same (the optimizer and ``state_dict`` see no
    difference); only their storage moves into ``self.flat``.
    """

    def __init__(self, params: Sequence[th.Tensor]) -> None:
        self.params = list(params)
        self.numel = [p.numel() for p in params]
        self.flat = th.cat([p.detach().reshape(-1) for p in params])
        offset = 0
        for p, n in zip(params, self.numel, strict=True):
            p.data = self.flat[offset : offset + n].view_as(p)
            offset += n
        self.square_avg = th.zeros_like(self.flat)

    def views(self, flat: th.Tensor) -> list[th.Tensor]:
        """``flat`` split into tensors shaped like the parameters (views)."""
        return [c.view_as(p) for c, p in zip(flat.split(self.numel), self.params, strict=True)]

    def cat(self, tensors: list[th.Tensor]) -> th.Tensor:
        """Parameter-shaped tensors as one flat tensor."""
        return th.cat([t.reshape(-1) for t in tensors])


@th.no_grad()
def rmsprop_step(optimizer: th.optim.Optimizer, flat: FlatParams, grad: th.Tensor) -> bool:
    """One ``torch.optim.RMSprop`` step with the given flat gradient.

    ``v ← α·v + (1 − α)·g²; p ← p − lr·g / (√v + ε)``: torch's non-centred RMSprop without
    momentum or weight decay. Its state (``step``, ``square_avg``) stays in torch's format,
    as views of one flat tensor, so ``optimizer.state_dict()``, ``load_state_dict`` and a
    later ``optimizer.step()`` all continue seamlessly.

    Returns:
        False (and does nothing) when the optimizer or its settings are not that case.
    """
    if type(optimizer) is not th.optim.RMSprop or len(optimizer.param_groups) != 1:
        return False
    group = optimizer.param_groups[0]
    if (
        group["momentum"] != 0
        or group["centered"]
        or group["weight_decay"] != 0
        or group["maximize"]
    ):
        return False
    state = optimizer.state
    p0 = flat.params[0]
    st0 = state.get(p0)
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
    alpha, eps, lr = group["alpha"], group["eps"], group["lr"]
    sq.mul_(alpha).addcmul_(grad, grad, value=1.0 - alpha)
    flat.flat.addcdiv_(grad, sq.sqrt().add_(eps), value=-lr)
    th._foreach_add_([state[p]["step"] for p in flat.params], 1.0)
    return True
