"""truck_lanes: deep RL of lane-change and speed decisions for a truck-semitrailer.

Importing the package registers ``TruckHighway-v0``, ``TruckOvertake-v0`` and
``TruckCrossing-v0`` with gymnasium.
Registration names the entry points as strings, so it imports neither the envs nor anything
above the simulator.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.2.0"

ENV_IDS = {
    "highway": "TruckHighway-v0",
    "overtake": "TruckOvertake-v0",
    "crossing": "TruckCrossing-v0",
}
"""Gymnasium id per scenario."""

for _scenario, _entry in (
    ("highway", "truck_env:TruckHighwayEnv"),
    ("overtake", "truck_env:TruckOvertakeEnv"),
    ("crossing", "crossing_env:TruckCrossingEnv"),
):
    if ENV_IDS[_scenario] not in registry:  # idempotent across reloads
        register(id=ENV_IDS[_scenario], entry_point=f"truck_lanes.envs.{_entry}")
