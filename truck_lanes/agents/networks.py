"""Q-network architectures of the paper (docs/training.md, paper §II-C.2).

Two networks map the 27-float observation to one Q-value per action:

* FCNN: 27 → 512 → 512 → n_actions with ReLU. This is SB3's own MLP with
  ``net_arch=[512, 512]`` on a :class:`~stable_baselines3.common.torch_layers.FlattenExtractor`.
* CNN: :class:`VehicleConvExtractor` (the permutation-invariant vehicle encoder) followed by
  SB3's MLP head with ``net_arch=[64]``.

:func:`net_policy_kwargs` gives the ``policy_kwargs`` for either, so the networks enter SB3
only through its documented seam.
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from torch import nn
from torch.nn import functional as F

from truck_lanes.sim import OBS_EGO, OBS_PER_VEHICLE
from truck_lanes.sim.validation import check_choice

N_EGO = OBS_EGO
"""Ego inputs s1..s3 at the start of the observation (the simulator's layout)."""
N_VEHICLE_FEATURES = OBS_PER_VEHICLE
"""Inputs per surrounding vehicle: Δs, Δv, lane offset (the simulator's layout)."""

ConvImpl = Literal["linear", "conv1d"]


class VehicleConvExtractor(BaseFeaturesExtractor):
    """The paper's CNN encoder for interchangeable vehicles (Hoel et al. 2018, Fig. 3).

    The 24 vehicle inputs form one channel of length 24. ``Conv1d(1→32, kernel 3, stride 3)``
    makes each of the 8 output positions see exactly one vehicle; ``Conv1d(32→32, kernel 1)``
    follows; both with ReLU. A max-pool over the 8 positions makes the result invariant to the
    order of the vehicles. The pooled 32 features are concatenated with the 3 ego inputs, so
    ``features_dim = 35``; the ``Linear 64 → ReLU → n_actions`` head is SB3's MLP
    (``net_arch=[64]``).

    A kernel-3 / stride-3 convolution over one channel is the same function as one
    ``nn.Linear(3, 32)`` shared by the 8 vehicles, and a kernel-1 convolution is a shared
    ``nn.Linear(32, 32)``. The parameters are stored as those linear layers (the Conv1d weight
    is ``linear.weight[:, None, :]``, the bias is the same); ``impl`` only chooses how the
    forward pass is computed. ``"linear"`` (the default) needs fewer, larger kernels and is
    the faster one on a CPU; ``"conv1d"`` is kept as the literal formulation for tests.

    Args:
        observation_space: Box of shape (3 + 3·n_vehicles,).
        n_filters1: filters of the first convolution (paper: 32).
        n_filters2: filters of the second convolution (paper: 32).
        impl: "linear" or "conv1d"; the same function either way.
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        n_filters1: int = 32,
        n_filters2: int = 32,
        impl: ConvImpl = "linear",
    ) -> None:
        obs_dim = int(observation_space.shape[0])
        n_vehicle_inputs = obs_dim - N_EGO
        if n_vehicle_inputs <= 0 or n_vehicle_inputs % N_VEHICLE_FEATURES:
            raise ValueError(
                f"observation of length {obs_dim} is not 3 ego inputs plus 3 per vehicle"
            )
        check_choice("impl", impl, ("linear", "conv1d"))
        super().__init__(observation_space, features_dim=n_filters2 + N_EGO)
        self.n_vehicles = n_vehicle_inputs // N_VEHICLE_FEATURES
        self.impl: ConvImpl = impl
        self.conv1 = nn.Linear(N_VEHICLE_FEATURES, n_filters1)
        self.conv2 = nn.Linear(n_filters1, n_filters2)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """Encode a batch of observations.

        Args:
            observations: (B, 27) float tensor.

        Returns:
            (B, 35) features: the 32 max-pooled vehicle features, then the 3 ego inputs.
        """
        ego = observations[:, :N_EGO]
        vehicles = observations[:, N_EGO:]
        if self.impl == "conv1d":
            pooled = self._conv1d_pool(vehicles)
        else:
            h = vehicles.reshape(-1, self.n_vehicles, N_VEHICLE_FEATURES)
            h = F.relu(self.conv1(h))
            h = F.relu(self.conv2(h))
            pooled = h.amax(dim=1)
        return th.cat((pooled, ego), dim=1)

    def _conv1d_pool(self, vehicles: th.Tensor) -> th.Tensor:
        x = vehicles.unsqueeze(1)  # (B, 1, 24): one channel
        x = F.relu(
            F.conv1d(x, self.conv1.weight.unsqueeze(1), self.conv1.bias, stride=N_VEHICLE_FEATURES)
        )  # (B, 32, 8)
        x = F.relu(F.conv1d(x, self.conv2.weight.unsqueeze(2), self.conv2.bias))  # (B, 32, 8)
        return F.max_pool1d(x, kernel_size=x.shape[2]).squeeze(2)


def net_policy_kwargs(
    net: str,
    *,
    hidden: tuple[int, ...] | list[int] | None = None,
    n_filters: tuple[int, int] | list[int] = (32, 32),
    impl: ConvImpl = "linear",
) -> dict[str, Any]:
    """SB3 ``policy_kwargs`` for one of the paper's networks.

    Args:
        net: "fcnn" or "cnn".
        hidden: hidden layer sizes of the MLP part; default [512, 512] for the FCNN and [64]
            (the paper's n_full) for the CNN head.
        n_filters: (n_conv1, n_conv2) filters of the CNN.
        impl: computation of the CNN's convolutions, see :class:`VehicleConvExtractor`.

    Returns:
        A dict with ``net_arch``, ``activation_fn`` and the features extractor.
    """
    if net == "fcnn":
        return {
            "net_arch": list(hidden) if hidden is not None else [512, 512],
            "activation_fn": nn.ReLU,
            "features_extractor_class": FlattenExtractor,
        }
    if net == "cnn":
        return {
            "net_arch": list(hidden) if hidden is not None else [64],
            "activation_fn": nn.ReLU,
            "features_extractor_class": VehicleConvExtractor,
            "features_extractor_kwargs": {
                "n_filters1": int(n_filters[0]),
                "n_filters2": int(n_filters[1]),
                "impl": impl,
            },
        }
    check_choice("net", net, ("fcnn", "cnn"))
    raise AssertionError("unreachable: both nets are built above")
