"""truck_lanes: deep RL of lane-change and speed decisions for a truck-semitrailer.

Importing the package registers ``TruckHighway-v0`` and ``TruckOvertake-v0`` with gymnasium.
"""

from truck_lanes import envs as envs  # registers the environments

__version__ = "0.1.0"
