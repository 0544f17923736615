"""The measurements and the filter runs behind the evaluation (see neucov.evaluation.sequence).

Frames: the filter's body is the IMU, T_world_imu = T_world_velo @ T_velo_imu. A LiDAR
measurement T_meas = T_true Exp(n) becomes T_meas @ T_velo_imu = T_true_imu Exp(Ad(T_imu_velo) n),
so its covariance moves with Ad(T_imu_velo); the filter's pose covariances move back with
Ad(T_velo_imu). All twists are [u; omega].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from neucov.evaluation.localizer import IcpMeasurement, MapLocalizer
from neucov.evaluation.motion import MotionInput
from neucov.kalman import ImuNoise, NavState, propagate, run_filter, update_pose
from neucov.kalman.imu import gravity_world
from neucov.lie import se3_adjoint, se3_inv


def _nav(T_world_imu: np.ndarray, v_world: np.ndarray) -> NavState:
    return NavState(T_world_imu[:3, :3], T_world_imu[:3, 3], v_world, np.zeros(3), np.zeros(3))


@dataclass(frozen=True)
class IcpChain:
    """The shared measurements and the ICP-only trajectory.

    measurements : one per frame, None where the frame has no map.
    poses : (F, 4, 4) T_world_velo: the ICP pose, or the dead-reckoned prediction without one.
    """

    measurements: tuple[IcpMeasurement | None, ...]
    poses: np.ndarray

    @property
    def measured_poses(self) -> np.ndarray:
        """(F, 4, 4) ICP poses, NaN where there was no measurement."""
        return np.stack(
            [np.full((4, 4), np.nan) if m is None else m.T_world_velo for m in self.measurements]
        )


def icp_chain(
    localizer: MapLocalizer,
    motion: MotionInput,
    frames: Sequence[int],
    T_init_world_velo: np.ndarray,
    v_init_world: np.ndarray,
    gravity_mps2: float,
) -> IcpChain:
    """The shared measurements: ICP of each scan from the previous ICP pose dead-reckoned with the
    IMU (the previous pose is the ICP result, or the prediction where there was none).

    Parameters
    ----------
    localizer, motion : ICP against the prior maps; IMU records of exactly `frames`.
    frames : (F,) evaluated frames.
    T_init_world_velo : (4, 4) the pose ICP of the first frame starts from.
    v_init_world : (3,) velocity of the IMU at the first frame, m/s, world frame.
    gravity_mps2 : gravity the IMU measures.
    """
    imu = motion.imu
    T_vi, T_iv = motion.T_velo_imu, se3_inv(motion.T_velo_imu)
    g = gravity_world(gravity_mps2)
    t = np.asarray(imu.times_s, dtype=float)
    noise = ImuNoise(gravity_mps2=gravity_mps2)
    out: list[IcpMeasurement | None] = []
    poses_imu: list[np.ndarray] = []
    for k, frame in enumerate(frames):
        if k == 0:
            T_pred_imu = T_init_world_velo @ T_vi
        else:
            T_prev = poses_imu[-1]
            if k == 1:
                v = np.asarray(v_init_world, dtype=float)
            else:
                # Mean velocity over [t_{k-2}, t_{k-1}] plus the IMU's acceleration over half of
                # it: the velocity at t_{k-1} under the filter's zero-order hold.
                dt0 = t[k - 1] - t[k - 2]
                a_world = poses_imu[-2][:3, :3] @ imu.accel_mps2[k - 2] + g
                v = (T_prev[:3, 3] - poses_imu[-2][:3, 3]) / dt0 + 0.5 * dt0 * a_world
            state, _ = propagate(
                _nav(T_prev, v), np.eye(9), imu.gyro_radps[k - 1], imu.accel_mps2[k - 1],
                t[k] - t[k - 1], noise,
            )  # fmt: skip
            T_pred_imu = state.T_world_body
        m = localizer.measure(frame, T_pred_imu @ T_iv)
        out.append(m)
        poses_imu.append(T_pred_imu if m is None else m.T_world_velo @ T_vi)
    return IcpChain(tuple(out), np.stack(poses_imu) @ T_iv)


def to_imu_covariance(C_velo: np.ndarray, T_velo_imu: np.ndarray) -> np.ndarray:
    Ad = se3_adjoint(se3_inv(T_velo_imu))
    return Ad @ C_velo @ Ad.T


def fuse(
    meas_velo: np.ndarray,
    sig_velo: np.ndarray,
    motion: MotionInput,
    T_init_world_velo: np.ndarray,
    v_init_world: np.ndarray,
    P_init: np.ndarray,
    noise: ImuNoise,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the filter on LiDAR measurements.

    Parameters
    ----------
    meas_velo : (F, 4, 4) measured T_world_velo (ignored where sig_velo is NaN).
    sig_velo : (F, 6, 6) their covariances, LiDAR frame; NaN marks a frame without measurement.
    motion : IMU records of the F frames and the extrinsic.
    T_init_world_velo, v_init_world : initial LiDAR pose and IMU velocity (world, m/s).
    P_init : (dim, dim) initial error covariance; noise : the filter's IMU noise model.

    Returns
    -------
    (F, 4, 4) T_world_velo, (F, 6, 6) their covariances in the LiDAR frame, (F,) NIS (NaN
    without measurement).
    """
    T_vi = motion.T_velo_imu
    has = np.isfinite(sig_velo).all(axis=(1, 2))
    meas_imu = np.where(has[:, None, None], np.nan_to_num(meas_velo) @ T_vi, np.eye(4))
    sig_imu = [
        to_imu_covariance(S, T_vi) if h else None for S, h in zip(sig_velo, has, strict=True)
    ]
    traj = run_filter(
        T_init_world_velo @ T_vi, v_init_world, P_init, motion.imu, meas_imu, sig_imu, noise
    )
    Ad = se3_adjoint(T_vi)
    return traj.poses @ se3_inv(T_vi), Ad @ traj.pose_covariances @ Ad.T, traj.nis


def closed_loop_measurements(
    localizer: MapLocalizer,
    motion: MotionInput,
    frames: Sequence[int],
    sig_velo: np.ndarray,
    T_init_world_velo: np.ndarray,
    v_init_world: np.ndarray,
    P_init: np.ndarray,
    noise: ImuNoise,
) -> np.ndarray:
    """Run the filter online, ICP of each scan from the filter's own prediction.

    Arguments as in :func:`fuse`, with the localizer in place of measurements. Returns the
    (F, 4, 4) measured T_world_velo, NaN where there was none; fusing them with :func:`fuse`
    repeats the online filter's arithmetic exactly.
    """
    imu, T_vi = motion.imu, motion.T_velo_imu
    T_iv = se3_inv(T_vi)
    t = np.asarray(imu.times_s, dtype=float)
    state, P = _nav(T_init_world_velo @ T_vi, v_init_world), np.asarray(P_init, dtype=float)
    out = np.full((len(frames), 4, 4), np.nan)
    for k, frame in enumerate(frames):
        if k > 0:
            state, P = propagate(
                state, P, imu.gyro_radps[k - 1], imu.accel_mps2[k - 1], t[k] - t[k - 1],
                noise,
            )  # fmt: skip
        if not np.isfinite(sig_velo[k]).all():
            continue
        m = localizer.measure(frame, state.T_world_body @ T_iv)
        if m is None:
            continue
        out[k] = m.T_world_velo
        step = update_pose(state, P, m.T_world_velo @ T_vi, to_imu_covariance(sig_velo[k], T_vi))
        state, P = step.state, step.P
    return out
