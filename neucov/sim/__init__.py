"""The built-in LiDAR simulator: a procedural world, an HDL-64E, a drive and its OXTS records.

``simulate_sequence`` writes a sequence in exactly the KITTI odometry layout, so every stage of
neucov runs on it as on real KITTI.
"""

from neucov.lazy import lazy_exports
from neucov.sim.sim_config import SimConfig

__all__ = ["ScanRenderer", "SimConfig", "SimulationResult", "simulate_sequence"]


# The simulator (Open3D's ray casting) loads on first use: neucov.config imports
# neucov.sim.sim_config and must stay cheap.
__getattr__ = lazy_exports(
    "neucov.sim", dict.fromkeys(
        ("ScanRenderer", "SimulationResult", "simulate_sequence"), "neucov.sim.simulate"
    ),
    globals(),
)  # fmt: skip
