"""Gymnasium environments of truck_lanes (registered on ``import truck_lanes``)."""

from truck_lanes import ENV_IDS
from truck_lanes.envs.actions import ACTION_NAMES, AGENTS, action_table, decide, episode_end
from truck_lanes.envs.baselines import (
    LookaheadPlanner,
    PlannerParams,
    ScriptedDriver,
    ceiling_params,
)
from truck_lanes.envs.crossing_env import CROSSING_ACTIONS, CrossingRewardParams, TruckCrossingEnv
from truck_lanes.envs.crossing_policies import (
    CrossingPlanner,
    CrossingPlannerParams,
    CrossingScriptedDriver,
    EmptyRoadDriver,
    GapAcceptanceDriver,
    GapAcceptanceParams,
)
from truck_lanes.envs.evaluation import (
    EVAL_SEED_BASE,
    PI_HIST_EDGES,
    EpisodeStats,
    EvalResult,
    evaluate,
    run_episodes,
)
from truck_lanes.envs.policies import Policy, make_policy
from truck_lanes.envs.safety import (
    INTERVENTIONS,
    SHIELD_INTERVENTIONS,
    LookaheadShield,
    SafetyLayer,
    SafetyParams,
    SafetyWrapper,
)
from truck_lanes.envs.truck_env import (
    SCENARIOS,
    VARIANTS,
    RewardParams,
    TruckEnv,
    TruckHighwayEnv,
    TruckOvertakeEnv,
    make_sim_params,
)

__all__ = [
    "ACTION_NAMES",
    "AGENTS",
    "CROSSING_ACTIONS",
    "ENV_IDS",
    "EVAL_SEED_BASE",
    "INTERVENTIONS",
    "PI_HIST_EDGES",
    "SCENARIOS",
    "SHIELD_INTERVENTIONS",
    "VARIANTS",
    "CrossingPlanner",
    "CrossingPlannerParams",
    "CrossingRewardParams",
    "CrossingScriptedDriver",
    "EmptyRoadDriver",
    "EpisodeStats",
    "EvalResult",
    "GapAcceptanceDriver",
    "GapAcceptanceParams",
    "LookaheadPlanner",
    "LookaheadShield",
    "PlannerParams",
    "Policy",
    "RewardParams",
    "SafetyLayer",
    "SafetyParams",
    "SafetyWrapper",
    "ScriptedDriver",
    "TruckCrossingEnv",
    "TruckEnv",
    "TruckHighwayEnv",
    "TruckOvertakeEnv",
    "action_table",
    "ceiling_params",
    "decide",
    "episode_end",
    "evaluate",
    "make_policy",
    "make_sim_params",
    "run_episodes",
]
