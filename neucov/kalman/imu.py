"""IMU records simulated from a ground-truth trajectory, for sequences that have no OXTS data.

Discretisation (the same one neucov.kalman.filter propagates with): one record per pose (at the
scan rate, about 10 Hz for KITTI); record k holds, zero-order, over [t_k, t_{k+1}).

- Gyro: w_k = log(R_k^T R_{k+1}) / dt_k, so R_{k+1} = R_k Exp(w_k dt_k) exactly.
- Velocity: v_k = central difference of positions, (p_{k+1} - p_{k-1}) / (t_{k+1} - t_{k-1}),
  second-order one-sided differences at both ends.
- Acceleration over the interval: a_k = (v_{k+1} - v_k) / dt_k. For uniform dt this is
  (p_{k+2} - p_{k+1} - p_k + p_{k-1}) / (2 dt^2), the mean of the second differences of positions
  at t_k and t_{k+1}, i.e. the second difference centred on the interval.
- Specific force: f_k = R_k^T (a_k - g_world), g_world = (0, 0, -gravity), in the body frame
  (at rest, f = (0, 0, +gravity) in a level body, as KITTI raw OXTS records it).

With these records the filter's zero-order-hold propagation reproduces the rotations exactly and
the central-difference velocities exactly at every record time; positions follow the trapezoid
rule on those velocities, whose per-step errors (the third difference of positions over 4)
telescope for uniform dt, so the noise-free position drift stays bounded by about
dt^2 |a_end - a_start| / 4 over any horizon instead of growing with it.

The last record has no interval after it and repeats the one before.

Because the noise-free records reproduce the poses they come from, the error of an IMU against
a trajectory is the difference between its records and the noise-free ones simulated from that
trajectory (:func:`measured_noise`): for an IMU simulated here it is exactly the noise and bias
that were added, whatever the poses' own jitter (differentiating cm-level ground-truth noise
twice gives accelerations of ~1 m/s^2, but the records carry them and the propagation reproduces
the jittered poses). The filter's IMU model (neucov.kalman.filter.ImuNoise) should be that
error: a larger gyro model lets ICP's attitude errors, correlated from scan to scan, into the
attitude, and through gravity into the position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neucov.datasets.reader import ImuRecords
from neucov.errors import DataError
from neucov.lie import so3_log


def gravity_world(gravity: float = 9.81) -> np.ndarray:
    """(3,) gravitational acceleration in the world frame (z up), m/s^2."""
    return np.array([0.0, 0.0, -float(gravity)])


def velocities_from_poses(T_world_imu: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """World-frame velocities of the IMU origin by central differences of the positions.

    Parameters
    ----------
    T_world_imu : (F, 4, 4) poses, F >= 3.
    times_s : (F,) strictly increasing times, seconds.

    Returns
    -------
    (F, 3) velocities in m/s, world frame; second-order one-sided differences at both ends.
    """
    T, t = _check_inputs(T_world_imu, times_s)
    p = T[:, :3, 3]
    v = np.empty_like(p)
    v[1:-1] = (p[2:] - p[:-2]) / (t[2:] - t[:-2])[:, None]
    v[0] = _one_sided(p[0], p[1], p[2], t[0], t[1], t[2])
    v[-1] = _one_sided(p[-1], p[-2], p[-3], t[-1], t[-2], t[-3])
    return v


def _one_sided(p0, p1, p2, t0, t1, t2) -> np.ndarray:
    # Derivative at t0 of the quadratic through (t0, p0), (t1, p1), (t2, p2); for uniform spacing
    # it is (-3 p0 + 4 p1 - p2) / (2 dt).
    h1, h2 = t1 - t0, t2 - t0
    return (p1 - p0) * h2 / (h1 * (h2 - h1)) - (p2 - p0) * h1 / (h2 * (h2 - h1))


def simulate_imu(
    T_world_imu: np.ndarray,
    times_s: np.ndarray,
    accel_noise: float = 0.0,
    gyro_noise: float = 0.0,
    accel_bias: np.ndarray | None = None,
    gyro_bias: np.ndarray | None = None,
    seed: int = 0,
    gravity: float = 9.81,
    frames: np.ndarray | None = None,
) -> ImuRecords:
    """Simulate IMU records from a ground-truth trajectory (see the module docstring).

    Parameters
    ----------
    T_world_imu : (F, 4, 4) ground-truth poses of the IMU (body) frame, world z up, F >= 3.
    times_s : (F,) strictly increasing record times, seconds.
    accel_noise : standard deviation of the white noise added to each accelerometer record, m/s^2
        (a per-record value: a continuous density n_a in m/s^2/sqrt(Hz) gives n_a / sqrt(dt)).
    gyro_noise : the same for the gyro, rad/s.
    accel_bias, gyro_bias : (3,) constant biases added to every record (default zero).
    seed : seed of the noise generator.
    gravity : magnitude of gravity, m/s^2.
    frames : (F,) frame index of each record (default 0..F-1).

    Returns
    -------
    ImuRecords with source "simulated"; accel_mps2 is the specific force in the body frame.
    """
    T, t = _check_inputs(T_world_imu, times_s)
    F = len(T)
    R = T[:, :3, :3]
    dt = np.diff(t)
    gyro = np.empty((F, 3))
    gyro[:-1] = so3_log(np.swapaxes(R[:-1], -1, -2) @ R[1:]) / dt[:, None]
    gyro[-1] = gyro[-2]
    v = velocities_from_poses(T, t)
    a_world = np.empty((F, 3))
    a_world[:-1] = (v[1:] - v[:-1]) / dt[:, None]
    a_world[-1] = a_world[-2]
    accel = np.einsum("fji,fj->fi", R, a_world - gravity_world(gravity))

    rng = np.random.default_rng(seed)
    accel = accel + accel_noise * rng.standard_normal((F, 3)) + _bias(accel_bias, "accel_bias")
    gyro = gyro + gyro_noise * rng.standard_normal((F, 3)) + _bias(gyro_bias, "gyro_bias")
    frames = np.arange(F) if frames is None else np.asarray(frames)
    if frames.shape != (F,):
        raise ValueError(f"simulate_imu: expected frames ({F},), got {frames.shape}")
    return ImuRecords(
        times_s=t, accel_mps2=accel, gyro_radps=gyro, frames=frames, source="simulated"
    )


@dataclass(frozen=True)
class MeasuredImuNoise:
    """The error of IMU records against a trajectory, per record (the filter's units).

    gyro_noise_radps, accel_noise_mps2 : RMS over records and axes of the error minus its
        per-axis mean, rad/s and m/s^2 (the white noise of one record).
    gyro_bias_radps, accel_bias_mps2 : (3,) the per-axis means (constant biases).
    n_records : the records compared (all but the last, which repeats the one before).
    """

    gyro_noise_radps: float
    accel_noise_mps2: float
    gyro_bias_radps: np.ndarray
    accel_bias_mps2: np.ndarray
    n_records: int


def measured_noise(
    T_world_imu: np.ndarray, times_s: np.ndarray, imu: ImuRecords, gravity: float = 9.81
) -> MeasuredImuNoise:
    """The per-record noise and bias of ``imu`` against the trajectory ``T_world_imu``: its
    records minus the noise-free records :func:`simulate_imu` makes from the trajectory.

    Parameters
    ----------
    T_world_imu : (F, 4, 4) poses of the IMU (body) frame at the records' times, F >= 3.
    times_s : (F,) the records' times, seconds.
    imu : F records (body frame; accel is the specific force).
    gravity : the gravity the records measure, m/s^2.
    """
    clean = simulate_imu(T_world_imu, times_s, gravity=gravity)
    gyro, accel = np.asarray(imu.gyro_radps, float), np.asarray(imu.accel_mps2, float)
    if gyro.shape != clean.gyro_radps.shape or accel.shape != clean.accel_mps2.shape:
        raise ValueError(
            f"measured_noise: {len(clean.times_s)} poses, but gyro {gyro.shape} and accel "
            f"{accel.shape}"
        )
    dg, da = (gyro - clean.gyro_radps)[:-1], (accel - clean.accel_mps2)[:-1]
    bg, ba = dg.mean(axis=0), da.mean(axis=0)
    return MeasuredImuNoise(
        gyro_noise_radps=float(np.sqrt(np.mean((dg - bg) ** 2))),
        accel_noise_mps2=float(np.sqrt(np.mean((da - ba) ** 2))),
        gyro_bias_radps=bg,
        accel_bias_mps2=ba,
        n_records=len(dg),
    )


def _bias(b: np.ndarray | None, name: str) -> np.ndarray:
    if b is None:
        return np.zeros(3)
    b = np.asarray(b, dtype=float)
    if b.shape != (3,):
        raise ValueError(f"simulate_imu: expected {name} (3,), got {b.shape}")
    return b


def _check_inputs(T_world_imu: np.ndarray, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T_world_imu, dtype=float)
    t = np.asarray(times_s, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < 3 or t.shape != (len(T),):
        raise ValueError(
            f"expected T_world_imu (F, 4, 4) with F >= 3 and times_s (F,), got {T.shape}, {t.shape}"
        )
    dt = np.diff(t)
    if not np.all(dt > 0):
        k = int(np.argmax(~(dt > 0)))
        raise DataError(
            f"record times must increase strictly; t[{k}]={t[k]} s, t[{k + 1}]={t[k + 1]} s",
            frame=k + 1,
        )
    if not np.all(np.isfinite(T)):
        k = int(np.argmax(~np.isfinite(T).all(axis=(1, 2))))
        raise DataError("pose is not finite", frame=k)
    return T, t
