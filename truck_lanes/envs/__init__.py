"""Gymnasium environments of truck_lanes, registered on ``import truck_lanes``."""

from gymnasium.envs.registration import register, registry

from truck_lanes.envs.actions import ACTION_NAMES, AGENTS, action_table, episode_end
from truck_lanes.envs.truck_env import (
    SCENARIOS,
    RewardParams,
    TruckEnv,
    TruckHighwayEnv,
    TruckOvertakeEnv,
    make_sim_params,
)

ENV_IDS = {"highway": "TruckHighway-v0", "overtake": "TruckOvertake-v0"}


def register_envs() -> None:
    """Register both envs; idempotent, so re-imports and reloads do not warn."""
    for env_id, cls in (("TruckHighway-v0", "TruckHighwayEnv"),
                        ("TruckOvertake-v0", "TruckOvertakeEnv")):
        if env_id not in registry:
            register(id=env_id, entry_point=f"truck_lanes.envs.truck_env:{cls}")


register_envs()

__all__ = [
    "ACTION_NAMES",
    "AGENTS",
    "ENV_IDS",
    "SCENARIOS",
    "RewardParams",
    "TruckEnv",
    "TruckHighwayEnv",
    "TruckOvertakeEnv",
    "action_table",
    "episode_end",
    "make_sim_params",
    "register_envs",
]
