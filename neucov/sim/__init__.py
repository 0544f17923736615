"""The built-in LiDAR simulator: a procedural world, an HDL-64E, a drive and its OXTS records.

``simulate_sequence`` writes a sequence in exactly the KITTI odometry layout, so every stage of
neucov runs on it as on real KITTI.
"""

from importlib import import_module
from typing import Any

from neucov.sim.sim_config import SimConfig

__all__ = ["SimConfig", "SimulationResult", "simulate_sequence"]


def __getattr__(name: str) -> Any:
    # The simulator (Open3D's ray casting) loads on first use: neucov.config imports
    # neucov.sim.sim_config and must stay cheap.
    if name not in ("SimulationResult", "simulate_sequence"):
        raise AttributeError(f"module 'neucov.sim' has no attribute {name!r}")
    value = getattr(import_module("neucov.sim.simulate"), name)
    globals()[name] = value
    return value
