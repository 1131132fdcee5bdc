"""Agents of the paper: Double DQN with the FCNN or the vehicle CNN (docs/training.md).

Layer: imports ``truck_lanes.envs`` and ``truck_lanes.sim`` at most, never Hydra.
"""

from truck_lanes.agents.buffers import PaperReplayBuffer
from truck_lanes.agents.callbacks import PaperEvalCallback, ProgressCallback
from truck_lanes.agents.checkpoints import RunRefused, model_checkpoints
from truck_lanes.agents.dqn import DoubleDQN
from truck_lanes.agents.ensemble import EnsembleDQN
from truck_lanes.agents.networks import VehicleConvExtractor, net_policy_kwargs
from truck_lanes.agents.per import PrioritizedReplayBuffer
from truck_lanes.agents.policy import SB3Policy, UncertaintyPolicy, load_policy
from truck_lanes.agents.run_dir import (
    ENV_SPEC_ATTR,
    EnvSpec,
    read_model_env_spec,
    recorded_env_spec,
)

__all__ = [
    "ENV_SPEC_ATTR",
    "DoubleDQN",
    "EnsembleDQN",
    "EnvSpec",
    "PaperEvalCallback",
    "PaperReplayBuffer",
    "PrioritizedReplayBuffer",
    "ProgressCallback",
    "RunRefused",
    "SB3Policy",
    "UncertaintyPolicy",
    "VehicleConvExtractor",
    "load_policy",
    "model_checkpoints",
    "net_policy_kwargs",
    "read_model_env_spec",
    "recorded_env_spec",
]
