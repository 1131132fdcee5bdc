"""Traffic simulation: numpy physics, compiled with numba. Imports neither gymnasium nor torch.

Modules:
    params: frozen parameter dataclasses with units.
    idm, mobil: longitudinal and lane-change driver models.
    kinematics: bicycle model (cars) and tractor–semitrailer model (ego).
    lateral: two-point visual steering controller.
    trajectory: position-indexed desired-speed trajectories.
    geometry: oriented-box collision tests.
    scenario: highway and overtaking initial states with the rejection rule.
    crossing: the unsignalled crossing, its kernels and :class:`CrossingSim`.
    layout: the state arrays' columns, the packed parameters and the observation layout.
    leaders: the neighbour searches of IDM and MOBIL.
    core: the batched kernels and :class:`BatchedSim`, with a typed view of the ego's status.
"""

from truck_lanes.sim.core import BatchedSim, EgoPose, EgoStatus, Scene, VehicleStatus
from truck_lanes.sim.layout import (
    OBS_EGO,
    OBS_PER_VEHICLE,
    OBS_SIZE,
    OBS_VEHICLES,
    obs_bounds,
    obs_slot,
)
from truck_lanes.sim.params import (
    SCENARIO_KINDS,
    TRAIN_VARIANT,
    VARIANTS,
    BodyParams,
    CrossingParams,
    IDMParams,
    LateralParams,
    MOBILParams,
    ScenarioParams,
    SimParams,
    TrafficParams,
    Variant,
    apply_variant,
    crossing_scenario,
    highway_scenario,
    overtake_scenario,
    variant_names,
)
from truck_lanes.sim.scenario import Scenario

__all__ = [
    "OBS_EGO",
    "OBS_PER_VEHICLE",
    "OBS_SIZE",
    "OBS_VEHICLES",
    "SCENARIO_KINDS",
    "TRAIN_VARIANT",
    "VARIANTS",
    "BatchedSim",
    "BodyParams",
    "CrossingParams",
    "EgoPose",
    "EgoStatus",
    "IDMParams",
    "LateralParams",
    "MOBILParams",
    "Scenario",
    "ScenarioParams",
    "Scene",
    "SimParams",
    "TrafficParams",
    "Variant",
    "VehicleStatus",
    "apply_variant",
    "crossing_scenario",
    "highway_scenario",
    "obs_bounds",
    "obs_slot",
    "overtake_scenario",
    "variant_names",
]
