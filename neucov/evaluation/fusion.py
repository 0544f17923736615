"""The measurements and the filter runs behind the evaluation (see neucov.evaluation.sequence).

Frames: the filter's body is the IMU, T_world_imu = T_world_velo @ T_velo_imu, and its world is
the level frame of MotionInput.T_level_world (gravity along its z). A LiDAR
measurement T_meas = T_true Exp(n) becomes T_meas @ T_velo_imu = T_true_imu Exp(Ad(T_imu_velo) n),
so its covariance moves with Ad(T_imu_velo); the filter's pose covariances move back with
Ad(T_velo_imu). All twists are [u; omega].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from neucov.evaluation.localizer import IcpMeasurement, MapLocalizer
from neucov.evaluation.motion import MotionInput
from neucov.kalman import ImuNoise, NavState, propagate_records, run_filter, update_pose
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
    localizer, motion : ICP against the prior maps; IMU records over `frames` (motion.rows).
    frames : (F,) evaluated frames.
    T_init_world_velo : (4, 4) the pose ICP of the first frame starts from.
    v_init_world : (3,) velocity of the IMU at the first frame, m/s, world frame.
    gravity_mps2 : gravity the IMU measures.
    """
    imu, rows = motion.imu, motion.rows
    T_vi, T_iv = motion.T_velo_imu, se3_inv(motion.T_velo_imu)
    L, L_inv = motion.T_level_world, se3_inv(motion.T_level_world)
    t = np.asarray(imu.times_s, dtype=float)
    noise = ImuNoise(gravity_mps2=gravity_mps2)
    out: list[IcpMeasurement | None] = []
    poses_imu: list[np.ndarray] = []  # T_level_imu: the IMU arithmetic runs in the level frame
    for k, frame in enumerate(frames):
        if k == 0:
            T_pred_imu = L @ T_init_world_velo @ T_vi
        else:
            T_prev = poses_imu[-1]
            if k == 1:
                v = L[:3, :3] @ np.asarray(v_init_world, dtype=float)
            else:
                # The velocity at t_{k-1} that carries pose k-2 to pose k-1 under the IMU's
                # records (zero-order hold): from pose k-2 at rest the records reach p_a with
                # velocity v_a, so p_{k-1} = p_a + v_{k-2} dt and v_{k-1} = v_{k-2} + v_a.
                dt0 = t[rows[k - 1]] - t[rows[k - 2]]
                rest, _ = propagate_records(
                    _nav(poses_imu[-2], np.zeros(3)), np.eye(9), imu, rows[k - 2], rows[k - 1],
                    noise,
                )  # fmt: skip
                v = (T_prev[:3, 3] - rest.p_world) / dt0 + rest.v_world
            state, _ = propagate_records(
                _nav(T_prev, v), np.eye(9), imu, rows[k - 1], rows[k], noise
            )
            T_pred_imu = state.T_world_body
        m = localizer.measure(frame, L_inv @ T_pred_imu @ T_iv)
        out.append(m)
        poses_imu.append(T_pred_imu if m is None else L @ m.T_world_velo @ T_vi)
    return IcpChain(tuple(out), L_inv @ np.stack(poses_imu) @ T_iv)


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
    motion : IMU records over the F frames (motion.rows) and the extrinsic.
    T_init_world_velo, v_init_world : initial LiDAR pose and IMU velocity (world, m/s).
    P_init : (dim, dim) initial error covariance; noise : the filter's IMU noise model.

    Returns
    -------
    (F, 4, 4) T_world_velo, (F, 6, 6) their covariances in the LiDAR frame, (F,) NIS (NaN
    without measurement).
    """
    T_vi, rows, L = motion.T_velo_imu, motion.rows, motion.T_level_world
    has = np.isfinite(sig_velo).all(axis=(1, 2))
    # Measurements sit on the records at the frames' times; the records between only propagate.
    # The filter runs in the level frame; its errors are body-frame twists (T_true = T Exp(xi)),
    # which a fixed change of the world frame leaves as they are.
    meas_imu = np.tile(np.eye(4), (len(motion.imu.times_s), 1, 1))
    meas_imu[rows[has]] = L @ np.nan_to_num(meas_velo[has]) @ T_vi
    sig_imu: list[np.ndarray | None] = [None] * len(meas_imu)
    for row, S in zip(rows[has], sig_velo[has], strict=True):
        sig_imu[row] = to_imu_covariance(S, T_vi)
    traj = run_filter(
        L @ T_init_world_velo @ T_vi, L[:3, :3] @ v_init_world, P_init, motion.imu, meas_imu,
        sig_imu, noise,
    )  # fmt: skip
    Ad = se3_adjoint(T_vi)
    pose_covs = Ad @ traj.pose_covariances[rows] @ Ad.T
    return se3_inv(L) @ traj.poses[rows] @ se3_inv(T_vi), pose_covs, traj.nis[rows]


def closed_loop_measurements(
    localizer: MapLocalizer,
    motion: MotionInput,
    frames: Sequence[int],
    sig_velo: np.ndarray,
    T_init_world_velo: np.ndarray,
    v_init_world: np.ndarray,
    P_init: np.ndarray,
    noise: ImuNoise,
    covariance_at: Callable[[IcpMeasurement], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Run the filter online, ICP of each scan from the filter's own prediction.

    Arguments as in :func:`fuse`, with the localizer in place of measurements; ``covariance_at``
    (optional) gives each measurement's covariance from the measurement itself (a closed form at
    the ICP result), in place of sig_velo, which then only marks the frames to measure. Returns
    the (F, 4, 4) measured T_world_velo, NaN where there was none, and the (F, 6, 6) covariances
    used; fusing them with :func:`fuse` repeats the online filter's arithmetic exactly.
    """
    imu, T_vi, rows, L = motion.imu, motion.T_velo_imu, motion.rows, motion.T_level_world
    T_iv, L_inv = se3_inv(T_vi), se3_inv(L)
    state = _nav(L @ T_init_world_velo @ T_vi, L[:3, :3] @ v_init_world)
    P = np.asarray(P_init, dtype=float)
    out = np.full((len(frames), 4, 4), np.nan)
    used = np.full((len(frames), 6, 6), np.nan)
    for k, frame in enumerate(frames):
        if k > 0:
            state, P = propagate_records(state, P, imu, rows[k - 1], rows[k], noise)
        if not np.isfinite(sig_velo[k]).all():
            continue
        m = localizer.measure(frame, L_inv @ state.T_world_body @ T_iv)
        if m is None:
            continue
        out[k] = m.T_world_velo
        used[k] = sig_velo[k] if covariance_at is None else covariance_at(m)
        T_meas_imu = L @ m.T_world_velo @ T_vi
        step = update_pose(state, P, T_meas_imu, to_imu_covariance(used[k], T_vi))
        state, P = step.state, step.P
    return out, used
