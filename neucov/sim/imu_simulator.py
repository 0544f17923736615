"""Simulated OXTS records (KITTI raw's 30 fields) from the drive, with IMU noise and bias.

The IMU sits at the LiDAR origin with its axes aligned (identity extrinsic), so the vehicle
frame of the records is the LiDAR frame: x forward, y left, z up. As in KITTI raw, ax..az are
the specific force (acceleration minus gravity) in the vehicle frame, so az is about +9.81 at
rest; af..au and wf..wu are the same vectors in the level frame (yaw only); lat/lon/alt come from
the map frame taken as a local tangent plane (x east, y north, z up) at ``origin``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neucov.sim.sim_config import SimConfig
from neucov.sim.trajectory import Drive, rotation_zyx

GRAVITY_MPS2 = 9.80665
EARTH_RADIUS_M = 6_378_137.0
#: Where the simulated map frame's origin is (Karlsruhe, where KITTI was recorded): deg, deg, m.
ORIGIN_LAT_LON_ALT = (49.0110, 8.4160, 115.0)


@dataclass(frozen=True)
class ImuBias:
    """The constant biases actually drawn: (3,) accel m/s^2 and (3,) gyro rad/s, vehicle frame."""

    accel_mps2: np.ndarray
    gyro_radps: np.ndarray


def draw_bias(settings: SimConfig, rng: np.random.Generator) -> ImuBias:
    """A bias of the configured magnitude (settings.imu_*_bias_*) on every axis, random signs."""
    signs = rng.choice([-1.0, 1.0], size=6)
    accel, gyro = settings.imu_accel_bias_mps2, settings.imu_gyro_bias_radps
    return ImuBias(signs[:3] * accel, signs[3:] * gyro)


def oxts_records(
    drive: Drive,
    settings: SimConfig,
    bias: ImuBias,
    rng: np.random.Generator,
    origin: tuple[float, float, float] = ORIGIN_LAT_LON_ALT,
) -> np.ndarray:
    """(F, 30) OXTS fields at the scan times, in the order of neucov.datasets.OXTS_FIELDS, with
    the white noise of settings.imu_accel_noise_mps2 / imu_gyro_noise_radps."""
    n = len(drive.times_s)
    R_map_velo = drive.T_map_velo[:, :3, :3]
    roll, pitch, yaw = drive.rpy_rad.T
    specific_force_map = drive.accel_map + [0.0, 0.0, GRAVITY_MPS2]
    accel = np.einsum("nji,nj->ni", R_map_velo, specific_force_map)
    accel = accel + bias.accel_mps2 + rng.normal(0.0, settings.imu_accel_noise_mps2, (n, 3))
    gyro_noise = rng.normal(0.0, settings.imu_gyro_noise_radps, (n, 3))
    gyro = drive.omega_velo + bias.gyro_radps + gyro_noise
    # Level frame = yaw only: rotate body vectors by Ry(pitch) @ Rx(roll).
    R_level_velo = rotation_zyx(roll, pitch, np.zeros(n))
    accel_level = np.einsum("nij,nj->ni", R_level_velo, accel)
    gyro_level = np.einsum("nij,nj->ni", R_level_velo, gyro)
    R_level = rotation_zyx(np.zeros(n), np.zeros(n), yaw)
    velocity_level = np.einsum("nji,nj->ni", R_level, drive.velocity_map)

    lat0, lon0, alt0 = origin
    xyz = drive.T_map_velo[:, :3, 3]
    lat = lat0 + np.rad2deg(xyz[:, 1] / EARTH_RADIUS_M)
    lon = lon0 + np.rad2deg(xyz[:, 0] / (EARTH_RADIUS_M * np.cos(np.deg2rad(lat0))))
    wrapped_yaw = np.angle(np.exp(1j * yaw))
    status = np.tile([0.05, 0.02, 4.0, 10.0, 4.0, 4.0, 4.0], (n, 1))
    return np.column_stack(
        [
            lat, lon, alt0 + xyz[:, 2], roll, pitch, wrapped_yaw,
            drive.velocity_map[:, 1], drive.velocity_map[:, 0], velocity_level,
            accel, accel_level, gyro, gyro_level, status,
        ]
    )  # fmt: skip
