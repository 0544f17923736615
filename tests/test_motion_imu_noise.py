"""The noise of an IMU simulated from ground truth, measured, and the filter model that matches it.

The reference is the filter's own propagation (neucov.kalman.propagate) from the true state: one
record held over its interval leaves a rotation residual of exactly the gyro error times dt and
a velocity residual of the rotated accelerometer error times dt, a second computation of the
error that neucov.kalman.measured_noise takes from the records.
"""

from __future__ import annotations

import numpy as np
import pytest

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.evaluation import matched_settings, motion_input
from neucov.kalman import (
    ImuNoise,
    NavState,
    measured_noise,
    propagate,
    simulate_imu,
    velocities_from_poses,
)
from neucov.lie import so3_log


def propagation_residuals(T, t, imu, gravity):
    """(K, 3) rotation residuals / dt (rad/s) and (K, 3) body-frame velocity residuals / dt
    (m/s^2) of one-step propagations from the true state."""
    v = velocities_from_poses(T, t)
    noise = ImuNoise(gravity_mps2=gravity)
    dw, da = [], []
    for k in range(len(T) - 1):
        dt = t[k + 1] - t[k]
        state = NavState(T[k, :3, :3], T[k, :3, 3], v[k], np.zeros(3), np.zeros(3))
        pred, _ = propagate(state, np.eye(9), imu.gyro_radps[k], imu.accel_mps2[k], dt, noise)
        dw.append(so3_log(T[k + 1, :3, :3].T @ pred.R_world_body) / dt)
        da.append(T[k, :3, :3].T @ (pred.v_world - v[k + 1]) / dt)
    return np.asarray(dw), np.asarray(da)


def kitti_poses(kitti_root, n):
    """The first n ground-truth LiDAR poses of sequence 00 at the sample's mean scan interval
    (its times.txt covers only the 41 scans)."""
    reader = KittiOdometryReader(kitti_root, "00")
    T = np.stack([reader.pose(f) for f in range(n)])
    times = np.asarray(reader.times_s, dtype=float)
    dt = np.nanmean(np.diff(times[np.isfinite(times)]))
    return T, np.arange(n) * dt


@pytest.mark.kitti
def test_measured_noise_is_the_error_the_filter_propagation_sees_on_real_poses(kitti_root):
    # KITTI's ground truth jitters at the cm level: its second differences are ~1 m/s^2, far
    # above the added noise, yet the error of the records is the added noise alone.
    T, t = kitti_poses(kitti_root, 400)
    gyro_sd, accel_sd, g = 0.002, 0.05, 9.80665
    imu = simulate_imu(T, t, accel_sd, gyro_sd, seed=3, gravity=g)
    got = measured_noise(T, t, imu, g)
    dw, da = propagation_residuals(T, t, imu, g)
    np.testing.assert_allclose(got.gyro_noise_radps, np.sqrt(np.mean((dw - dw.mean(0)) ** 2)),
                               rtol=1e-3)  # fmt: skip
    np.testing.assert_allclose(got.accel_noise_mps2, np.sqrt(np.mean((da - da.mean(0)) ** 2)),
                               rtol=1e-3)  # fmt: skip
    # 1197 samples of each: the sample deviation is within 3/sqrt(2 * 1197) = 6% of the truth.
    assert got.gyro_noise_radps == pytest.approx(gyro_sd, rel=0.06)
    assert got.accel_noise_mps2 == pytest.approx(accel_sd, rel=0.06)
    p = T[:, :3, 3]
    jitter = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1) / np.diff(t)[1:] ** 2
    assert np.sqrt(np.mean(jitter**2)) > 10 * accel_sd


def test_measured_noise_separates_a_constant_bias_from_the_white_noise():
    t = np.arange(600) * 0.1
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, 0, 3] = 8 * t + 0.5 * np.sin(0.4 * t)
    T[:, :3, :3] = np.stack([np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0],
                                       [0, 0, 1]]) for a in 0.2 * np.sin(0.3 * t)])  # fmt: skip
    ba, bg = np.array([0.1, -0.2, 0.05]), np.array([1e-3, 0.0, -2e-3])
    imu = simulate_imu(T, t, 0.03, 0.001, accel_bias=ba, gyro_bias=bg, seed=1)
    got = measured_noise(T, t, imu)
    np.testing.assert_allclose(got.accel_bias_mps2, ba, atol=4 * 0.03 / np.sqrt(599))
    np.testing.assert_allclose(got.gyro_bias_radps, bg, atol=4 * 0.001 / np.sqrt(599))
    assert got.accel_noise_mps2 == pytest.approx(0.03, rel=0.08)
    assert got.gyro_noise_radps == pytest.approx(0.001, rel=0.08)
    assert got.n_records == len(t) - 1


@pytest.mark.kitti
def test_the_filter_model_matched_to_an_imu_simulated_from_ground_truth(kitti_root):
    reader = KittiOdometryReader(kitti_root, "00")
    frames = list(range(41))
    cfg = build_config(
        {"kalman": {"use_reader_imu": False, "gyro_noise_radps": 0.03, "accel_noise_mps2": 0.1,
                    "sim_imu_gyro_noise_radps": 0.004, "sim_imu_accel_noise_mps2": 0.08}}
    )  # fmt: skip
    motion = motion_input(reader, frames, cfg.kalman, seed=2)
    assert motion.imu_source == "ground truth" and motion.imu_noise is not None
    # 120 samples: within 3/sqrt(240) = 20% of the configured noise.
    assert motion.imu_noise.gyro_noise_radps == pytest.approx(0.004, rel=0.2)
    assert motion.imu_noise.accel_noise_mps2 == pytest.approx(0.08, rel=0.2)
    matched = matched_settings(cfg.kalman, motion)
    assert matched.noise.gyro_noise_radps == motion.imu_noise.gyro_noise_radps
    assert matched.noise.accel_noise_mps2 == motion.imu_noise.accel_noise_mps2
    # Everything else is the section as given.
    keep = set(type(cfg.kalman).model_fields) - {"gyro_noise_radps", "accel_noise_mps2"}
    assert matched.model_dump(include=keep) == cfg.kalman.model_dump(include=keep)


def test_a_reader_imu_keeps_the_configured_filter_model(sim_root):
    reader = KittiOdometryReader(sim_root, "00")
    cfg = build_config({"kalman": {"gyro_noise_radps": 0.03}})
    motion = motion_input(reader, reader.frames[:10], cfg.kalman)
    assert motion.imu_source.startswith("reader") and motion.imu_noise is None
    assert matched_settings(cfg.kalman, motion) == cfg.kalman
