"""A Velodyne HDL-64E model: ray casting against the world, range noise, dropouts, reflectance.

The beams are spread evenly from +2.0 deg to -24.8 deg elevation; one revolution fires every beam
at ``n_azimuth`` evenly spaced azimuths (2,000 at 10 Hz is close to the real sensor's 0.17 deg).
Points are returned in the LiDAR frame (x forward, y left, z up).

Not modelled: motion distortion. Every ray of a scan is cast from the single pose the scan is
stamped with, as if the revolution were instantaneous (KITTI odometry scans are de-skewed the
same way in most pipelines, but the raw ones are not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from neucov.sim import meshes as m
from neucov.sim.world import World

# Diffuse reflectivity per SemanticKITTI class; reflectance = reflectivity x incidence falloff.
_REFLECTIVITY = {
    m.ROAD: 0.22, m.PARKING: 0.28, m.SIDEWALK: 0.35, m.OTHER_GROUND: 0.30, m.BUILDING: 0.45,
    m.FENCE: 0.40, m.OTHER_STRUCTURE: 0.50, m.VEGETATION: 0.30, m.TRUNK: 0.35, m.TERRAIN: 0.30,
    m.POLE: 0.55, m.TRAFFIC_SIGN: 0.95, m.CAR: 0.60,
}  # fmt: skip
_REFLECTIVITY_LUT = np.full(256, 0.3)
for _cls, _r in _REFLECTIVITY.items():
    _REFLECTIVITY_LUT[_cls] = _r


@dataclass(frozen=True, kw_only=True)
class Hdl64e:
    """Sensor parameters; the four the simulator's settings choose (neucov.sim.sim_config.SimConfig
    holds their defaults) have none here.

    n_beams : lasers, evenly spread from ``elevation_max_deg`` down to ``elevation_min_deg``.
    n_azimuth : firings per revolution.
    min_range_m, max_range_m : returns outside are discarded.
    range_noise_m : standard deviation of the Gaussian range noise.
    dropout : probability that a return is lost.
    """

    n_beams: int
    n_azimuth: int
    elevation_max_deg: float = 2.0
    elevation_min_deg: float = -24.8
    min_range_m: float = 2.5
    max_range_m: float = 120.0
    range_noise_m: float
    dropout: float

    def directions_velo(self, azimuth_offset_rad: float = 0.0) -> np.ndarray:
        """(n_beams * n_azimuth, 3) unit ray directions in the LiDAR frame.

        Beam-major: the top beam's full revolution first; each revolution starts behind the sensor
        and turns clockwise seen from above, as the HDL-64E spins.
        """
        elevation = np.deg2rad(
            np.linspace(self.elevation_max_deg, self.elevation_min_deg, self.n_beams)
        )
        azimuth = np.pi - (np.arange(self.n_azimuth) + 0.5) * 2 * np.pi / self.n_azimuth
        azimuth = azimuth + azimuth_offset_rad
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        return np.stack(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1
        ).reshape(-1, 3)


@dataclass(frozen=True)
class SimulatedScan:
    """One simulated revolution.

    points_velo : (N, 3) float64, metres, LiDAR frame.
    reflectance : (N,) float64 in [0, 1].
    semantic : (N,) uint16 SemanticKITTI class ids.
    instance : (N,) uint16 instance ids.
    """

    points_velo: np.ndarray
    reflectance: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray

    def __len__(self) -> int:
        return len(self.points_velo)


def simulate_scan(
    world: World,
    T_map_velo: np.ndarray,
    sensor: Hdl64e,
    rng: np.random.Generator,
    noise_rng: np.random.Generator | None = None,
) -> SimulatedScan:
    """Cast one revolution from the LiDAR pose ``T_map_velo`` (4, 4) and return its points.

    The azimuth phase of the revolution is drawn from ``rng``; range noise, dropouts and the
    reflectance noise from ``noise_rng``, or from ``rng`` after the phase when it is None. With
    the phase's generator kept and another ``noise_rng``, the same rays meet the same surfaces
    and only the sensor's noise is drawn again.
    """
    dirs_velo = sensor.directions_velo(rng.uniform(0.0, 2 * np.pi / sensor.n_azimuth))
    rng = rng if noise_rng is None else noise_rng
    R, t = T_map_velo[:3, :3], T_map_velo[:3, 3]
    dirs_map = dirs_velo @ R.T
    rays = np.hstack([np.broadcast_to(t, dirs_map.shape), dirs_map]).astype(np.float32)
    hit = world.scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy().astype(np.float64)
    triangle = hit["primitive_ids"].numpy().astype(np.int64)
    normals_map = hit["primitive_normals"].numpy().astype(np.float64)

    n = len(t_hit)
    r = t_hit + rng.normal(0.0, sensor.range_noise_m, n)
    keep = np.isfinite(t_hit) & (r >= sensor.min_range_m) & (r <= sensor.max_range_m)
    keep &= rng.random(n) >= sensor.dropout
    idx = np.flatnonzero(keep)
    semantic = world.semantic[triangle[idx]]
    cos_incidence = np.abs(np.einsum("ij,ij->i", normals_map[idx], dirs_map[idx]))
    reflectance = _REFLECTIVITY_LUT[semantic] * (0.35 + 0.65 * cos_incidence)
    reflectance = np.clip(reflectance + rng.normal(0.0, 0.02, len(idx)), 0.0, 1.0)
    return SimulatedScan(
        points_velo=dirs_velo[idx] * r[idx, None],
        reflectance=reflectance,
        semantic=semantic,
        instance=world.instance[triangle[idx]],
    )
