"""Run the error-state EKF over a sequence, and the "ICP only" baseline.

Step 0 starts from the given initial state; every later step k propagates from t_{k-1} with IMU
record k-1 and then applies measurement k when there is one (see neucov.kalman.filter).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from neucov.datasets.reader import ImuRecords
from neucov.errors import DataError
from neucov.kalman.filter import (
    FilterStep,
    ImuNoise,
    NavState,
    pose_covariance,
    propagate,
    update_pose,
)


@dataclass(frozen=True)
class PoseTrajectory:
    """Estimated poses of a sequence with the covariance claimed for each.

    times_s : (F,) seconds.
    poses : (F, 4, 4) T_world_body.
    pose_covariances : (F, 6, 6) covariance of xi in T_true = T Exp(xi), twist order [u; omega].
    """

    times_s: np.ndarray
    poses: np.ndarray
    pose_covariances: np.ndarray

    @property
    def positions(self) -> np.ndarray:
        """(F, 3) positions, metres, world frame."""
        return self.poses[:, :3, 3]


@dataclass(frozen=True)
class FilterTrajectory(PoseTrajectory):
    """What run_filter returns, one row per record time (in addition to PoseTrajectory's fields).

    velocities : (F, 3) m/s, world frame.
    biases : (F, 6) gyro bias (rad/s) then accelerometer bias (m/s^2); zero when not estimated.
    covariances : (F, dim, dim) error-state covariances (order dp, dtheta, dv[, dbg, dba]).
    innovations : (F, 6) z = log(T_prior^-1 T_meas), NaN where there was no measurement.
    innovation_covs : (F, 6, 6) S, NaN where there was no measurement.
    nis : (F,) z^T S^-1 z, NaN where there was no measurement.
    updated : (F,) bool, whether a measurement was applied.
    """

    velocities: np.ndarray
    biases: np.ndarray
    covariances: np.ndarray
    innovations: np.ndarray
    innovation_covs: np.ndarray
    nis: np.ndarray
    updated: np.ndarray


def run_filter(
    T_init: np.ndarray,
    v_init: np.ndarray,
    P_init: np.ndarray,
    imu: ImuRecords,
    measurements: np.ndarray,
    covariances: np.ndarray | Sequence[np.ndarray | None],
    noise: ImuNoise = ImuNoise(),
    gyro_bias_init: np.ndarray | None = None,
    accel_bias_init: np.ndarray | None = None,
) -> FilterTrajectory:
    """Fuse IMU records and ICP pose measurements over a sequence.

    Parameters
    ----------
    T_init : (4, 4) initial T_world_body at imu.times_s[0].
    v_init : (3,) initial velocity, m/s, world frame.
    P_init : (dim, dim) initial error covariance, dim = noise.dim.
    imu : F records; record k holds over [t_k, t_{k+1}).
    measurements : (F, 4, 4) ICP poses T_world_body, one per record time.
    covariances : (F, 6, 6) measurement covariances in [u; omega], or a length-F sequence whose
        None entries mark steps without a measurement.
    noise : IMU noise model; also selects whether biases are estimated.
    gyro_bias_init, accel_bias_init : (3,) initial biases (default zero).

    Raises
    ------
    DataError
        When a measurement or an IMU record is not finite, record times do not increase, or a
        measurement covariance is not symmetric positive definite; the message names the frame.
    """
    t = np.asarray(imu.times_s, dtype=float)
    F = len(t)
    meas = np.asarray(measurements, dtype=float)
    if meas.shape != (F, 4, 4) or len(covariances) != F:
        raise ValueError(
            f"run_filter: {F} IMU records, but measurements {meas.shape} and "
            f"{len(covariances)} covariances"
        )
    dim = noise.dim
    P = np.asarray(P_init, dtype=float)
    if P.shape != (dim, dim):
        raise ValueError(f"run_filter: expected P_init ({dim}, {dim}), got {P.shape}")
    frames = np.asarray(imu.frames)
    state = NavState(
        R_world_body=np.asarray(T_init, dtype=float)[:3, :3],
        p_world=np.asarray(T_init, dtype=float)[:3, 3],
        v_world=np.asarray(v_init, dtype=float),
        gyro_bias=np.zeros(3) if gyro_bias_init is None else np.asarray(gyro_bias_init, float),
        accel_bias=np.zeros(3) if accel_bias_init is None else np.asarray(accel_bias_init, float),
    )

    sigmas = _measurement_covariances(meas, covariances, frames)
    _check_imu(imu, frames)

    steps: list[FilterStep] = []
    for k in range(F):
        if k > 0:
            state, P = propagate_records(state, P, imu, k - 1, k, noise)
        if sigmas[k] is None:
            steps.append(FilterStep(state, P))
            continue
        step = update_pose(state, P, meas[k], sigmas[k])
        state, P = step.state, step.P
        steps.append(step)
    return _collect(t, steps)


def propagate_records(
    state: NavState, P: np.ndarray, imu: ImuRecords, start: int, stop: int, noise: ImuNoise
) -> tuple[NavState, np.ndarray]:
    """Propagate from the time of record ``start`` to that of record ``stop`` (> start) through
    records start .. stop-1, each held over its interval (neucov.kalman.filter.propagate): one
    scan interval when the IMU runs faster than the scans."""
    t = np.asarray(imu.times_s, dtype=float)
    for i in range(start, stop):
        state, P = propagate(state, P, imu.gyro_radps[i], imu.accel_mps2[i], t[i + 1] - t[i], noise)
    return state, P


def _check_imu(imu: ImuRecords, frames: np.ndarray) -> None:
    # Checked once up front, so a bad record fails before any work and names its frame.
    t = np.asarray(imu.times_s, dtype=float)
    dt = np.diff(t)
    if not np.all(dt > 0):
        k = int(np.argmax(~(dt > 0))) + 1
        raise DataError(f"record time {t[k]} s does not follow {t[k - 1]} s", frame=int(frames[k]))
    # The last record is never used: it would hold beyond the last scan.
    ok = np.isfinite(imu.gyro_radps[:-1]).all(axis=1) & np.isfinite(imu.accel_mps2[:-1]).all(axis=1)
    if not ok.all():
        k = int(np.argmax(~ok))
        raise DataError(
            f"IMU record is not finite: gyro {imu.gyro_radps[k]}, accel {imu.accel_mps2[k]}",
            frame=int(frames[k]),
        )


def _measurement_covariances(
    meas: np.ndarray, covariances: np.ndarray | Sequence[np.ndarray | None], frames: np.ndarray
) -> list[np.ndarray | None]:
    given = [k for k, S in enumerate(covariances) if S is not None]
    sigmas: list[np.ndarray | None] = [None] * len(meas)
    if not given:
        return sigmas
    for k in given:
        S = np.asarray(covariances[k], dtype=float)
        if S.shape != (6, 6):
            raise DataError(
                f"measurement covariance has shape {S.shape}, not (6, 6)", frame=int(frames[k])
            )
        sigmas[k] = S
    S = np.stack([sigmas[k] for k in given])
    finite = np.isfinite(meas[given]).all(axis=(1, 2)) & np.isfinite(S).all(axis=(1, 2))
    scale = np.abs(S).max(axis=(1, 2))
    symmetric = np.abs(S - np.swapaxes(S, 1, 2)).max(axis=(1, 2)) <= 1e-8 * scale + 1e-300
    for ok, what in (
        (finite, "measured pose or covariance is not finite"),
        (symmetric, "measurement covariance is not symmetric"),
    ):
        if not ok.all():
            k = given[int(np.argmax(~ok))]
            raise DataError(
                f"{what}: pose {meas[k].tolist()}, cov {sigmas[k].tolist()}", frame=int(frames[k])
            )
    try:
        np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(S)
        k = given[int(np.argmax(~(eig > 0).all(axis=1)))]
        raise DataError(
            f"measurement covariance is not positive definite (eigenvalues "
            f"{np.linalg.eigvalsh(sigmas[k]).tolist()})",
            frame=int(frames[k]),
        ) from None
    return sigmas


def _collect(t: np.ndarray, steps: list[FilterStep]) -> FilterTrajectory:
    nan6, nan66 = np.full(6, np.nan), np.full((6, 6), np.nan)
    return FilterTrajectory(
        times_s=t,
        poses=np.stack([s.state.T_world_body for s in steps]),
        pose_covariances=np.stack([pose_covariance(s.state, s.P) for s in steps]),
        velocities=np.stack([s.state.v_world for s in steps]),
        biases=np.stack([np.concatenate([s.state.gyro_bias, s.state.accel_bias]) for s in steps]),
        covariances=np.stack([s.P for s in steps]),
        innovations=np.stack([nan6 if s.innovation is None else s.innovation for s in steps]),
        innovation_covs=np.stack(
            [nan66 if s.innovation_cov is None else s.innovation_cov for s in steps]
        ),
        nis=np.array([np.nan if s.nis is None else s.nis for s in steps]),
        updated=np.array([s.innovation is not None for s in steps]),
    )


def icp_only(
    times_s: np.ndarray, measurements: np.ndarray, covariances: np.ndarray | None = None
) -> PoseTrajectory:
    """The "ICP only" baseline: the measured poses themselves.

    Parameters
    ----------
    times_s : (F,) seconds.
    measurements : (F, 4, 4) ICP poses T_world_body.
    covariances : (F, 6, 6) their covariances, [u; omega]; NaN when not given.
    """
    T = np.asarray(measurements, dtype=float)
    t = np.asarray(times_s, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or t.shape != (len(T),):
        raise ValueError(
            f"icp_only: expected times (F,) and poses (F, 4, 4), got {t.shape}, {T.shape}"
        )
    C = np.full((len(T), 6, 6), np.nan) if covariances is None else np.asarray(covariances, float)
    if C.shape != (len(T), 6, 6):
        raise ValueError(f"icp_only: expected covariances ({len(T)}, 6, 6), got {C.shape}")
    return PoseTrajectory(t, T.copy(), C)
