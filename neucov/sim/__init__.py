"""The built-in LiDAR simulator: a procedural world, an HDL-64E, a drive and its OXTS records.

``simulate_sequence`` writes a sequence in exactly the KITTI odometry layout, so every stage of
neucov runs on it as on real KITTI.
"""

from neucov.sim.settings import SimConfig
from neucov.sim.simulate import SimulationResult, simulate_sequence

__all__ = ["SimConfig", "SimulationResult", "simulate_sequence"]
