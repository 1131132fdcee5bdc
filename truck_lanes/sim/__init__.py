"""Traffic simulation: numpy physics, compiled with numba. Imports neither gymnasium nor torch.

Modules:
    params: frozen parameter dataclasses with units.
    idm, mobil: longitudinal and lane-change driver models.
    kinematics: bicycle model (cars) and tractor–semitrailer model (ego).
    lateral: two-point visual steering controller.
    trajectory: position-indexed desired-speed trajectories.
    geometry: oriented-box collision tests.
    scenario: highway and overtaking initial states with the rejection rule.
    core: the batched kernels and :class:`BatchedSim`.
"""

from truck_lanes.sim._jit_cache import invalidate_stale_cache
from truck_lanes.sim.core import OBS_SIZE, BatchedSim, Scene
from truck_lanes.sim.params import (
    BodyParams,
    IDMParams,
    LateralParams,
    MOBILParams,
    ScenarioParams,
    SimParams,
    TrafficParams,
    highway_scenario,
    overtake_scenario,
)
from truck_lanes.sim.scenario import Scenario

# numba's on-disk cache only notices edits to the file that defines a kernel, not to the
# files of the functions it calls; the kernels load it at their first call, so drop it here
# whenever any simulator source changed.
invalidate_stale_cache()

__all__ = [
    "OBS_SIZE",
    "BatchedSim",
    "BodyParams",
    "IDMParams",
    "LateralParams",
    "MOBILParams",
    "Scenario",
    "ScenarioParams",
    "Scene",
    "SimParams",
    "TrafficParams",
    "highway_scenario",
    "overtake_scenario",
]
