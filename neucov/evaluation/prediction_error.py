"""The filter's one-step prediction error: the start distribution of the deployment regime.

In the filter, ICP of scan k starts from the IMU prediction of pose k, so the covariance the
filter needs is the spread of ICP's result from starts drawn like that prediction's error.
:func:`prediction_errors` measures it from the true state at frame k-1 (propagate one scan
interval with the IMU record and compare with the true pose at k); :func:`chain_prediction_errors`
measures it on the filter's own ICP chain (`neucov.evaluation.fusion.icp_chain`). The pipeline
writes the result as the deployment regime's sigmas (neucov.generation.regime).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neucov.figures import save_figure


@dataclass(frozen=True)
class PredictionError:
    """One-step IMU prediction errors of a sequence, LiDAR frame of the true pose.

    errors : (K, 6) xi = log(T_gt_k^-1 T_pred_k), [u (m); omega (rad)]: the predicted pose is
        T_gt_k Exp(xi), the convention of the trials' start T_init = Exp(xi) with T_gt = I.
    cov : (6, 6) 1/K sum xi xi^T (zero-mean second moment, like the perturbation's law).
    """

    errors: np.ndarray
    cov: np.ndarray

    @property
    def sigma_m(self) -> tuple[float, float, float]:
        """RMS translation error per axis x, y, z (metres)."""
        s = np.sqrt(np.diag(self.cov)[:3])
        return float(s[0]), float(s[1]), float(s[2])

    @property
    def sigma_deg(self) -> tuple[float, float, float]:
        """RMS rotation error per axis roll, pitch, yaw (degrees)."""
        s = np.rad2deg(np.sqrt(np.diag(self.cov)[3:]))
        return float(s[0]), float(s[1]), float(s[2])


def prediction_errors(
    T_world_velo: np.ndarray,
    times_s: np.ndarray,
    gyro_radps: np.ndarray,
    accel_mps2: np.ndarray,
    T_velo_imu: np.ndarray | None = None,
    *,
    gravity_mps2: float,
) -> PredictionError:
    """The filter's one-step prediction error over a sequence, from the true state.

    For k = 1 .. F-1: the true IMU state at k-1 (pose from ground truth, velocity from the
    poses, neucov.kalman.velocities_from_poses) is propagated over t_k - t_{k-1} with IMU record
    k-1 held constant (the filter's zero-order hold, neucov.kalman.propagate), and compared with
    the true LiDAR pose at k.

    Parameters
    ----------
    T_world_velo : (F, 4, 4) ground-truth LiDAR poses, F >= 3.
    times_s : (F,) seconds, increasing.
    gyro_radps, accel_mps2 : (F, 3) IMU records, body (IMU) frame, record k at t_k.
    T_velo_imu : (4, 4) IMU pose in the LiDAR frame (identity by default).
    gravity_mps2 : gravity the accelerometer measures (the kalman section's gravity_mps2).
    """
    from neucov.kalman import ImuNoise, NavState, propagate, velocities_from_poses
    from neucov.lie import se3_inv, se3_log

    T = np.asarray(T_world_velo, dtype=float)
    t = np.asarray(times_s, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) < 3 or t.shape != (len(T),):
        raise ValueError(
            f"prediction_errors: expected (F, 4, 4) poses and (F,) times with F >= 3, got "
            f"{T.shape} and {t.shape}"
        )
    T_vi = np.eye(4) if T_velo_imu is None else np.asarray(T_velo_imu, dtype=float)
    T_iv = se3_inv(T_vi)
    T_imu = T @ T_vi
    v = velocities_from_poses(T_imu, t)
    noise = ImuNoise(gravity_mps2=gravity_mps2)
    errors = []
    for k in range(1, len(T)):
        state = NavState(T_imu[k - 1, :3, :3], T_imu[k - 1, :3, 3], v[k - 1], np.zeros(3),
                         np.zeros(3))  # fmt: skip
        pred, _ = propagate(state, np.eye(9), gyro_radps[k - 1], accel_mps2[k - 1],
                            t[k] - t[k - 1], noise)  # fmt: skip
        errors.append(se3_log(se3_inv(T[k]) @ (pred.T_world_body @ T_iv)))
    xi = np.asarray(errors)
    return PredictionError(xi, xi.T @ xi / len(xi))


def pooled(errors: Iterable[PredictionError]) -> PredictionError:
    """The prediction error of several sequences together (their errors stacked)."""
    xi = np.concatenate([e.errors for e in errors])
    return PredictionError(xi, xi.T @ xi / len(xi))


def plot_prediction_error(error: PredictionError, path: str | Path, title: str = "") -> Path:
    """Histograms of the six error components with the configured-Gaussian overlay; a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ("x (cm)", "y (cm)", "z (cm)", "roll (deg)", "pitch (deg)", "yaw (deg)")
    scale = np.array([100.0] * 3 + [np.rad2deg(1.0)] * 3)
    fig, axes = plt.subplots(2, 3, figsize=(10, 5.5))
    for i, ax in enumerate(axes.ravel()):
        values = error.errors[:, i] * scale[i]
        ax.hist(values, bins=30, density=True, alpha=0.7)
        sd = np.sqrt(error.cov[i, i]) * scale[i]
        if sd > 0:
            grid = np.linspace(-4 * sd, 4 * sd, 200)
            ax.plot(grid, np.exp(-0.5 * (grid / sd) ** 2) / (sd * np.sqrt(2 * np.pi)), "k-")
        ax.set_title(f"{names[i]}: rms {sd:.3g}")
    fig.suptitle(title or f"one-step IMU prediction error ({len(error.errors)} steps)")
    fig.tight_layout()
    saved = save_figure(fig, path)
    plt.close(fig)
    return saved


def chain_prediction_errors(reader, localizer, motion, frames, gravity_mps2: float):
    """The filter's own one-step prediction error: ICP of scan k starts from the previous ICP
    pose propagated with the IMU (neucov.evaluation.fusion.icp_chain, the measurements every
    strategy shares); the error of that start against ground truth is what the deployment
    regime's trials must be drawn like. Returns a :class:`PredictionError` over the frames
    after the first two (whose start uses the true initial state).

    Parameters
    ----------
    reader : the sequence (ground truth); localizer : ICP against its prior maps;
    motion : IMU records over `frames` (neucov.evaluation.motion_input);
    frames : (F,) consecutive frames, F >= 4; gravity_mps2 : the gravity the IMU measures (the
    kalman section's gravity_mps2).
    """
    from neucov.evaluation.fusion import icp_chain
    from neucov.kalman import velocities_from_poses
    from neucov.lie import se3_inv, se3_log

    frames = [int(f) for f in frames]
    T_gt = np.stack([reader.pose(f) for f in frames])
    v0 = velocities_from_poses(T_gt @ motion.T_velo_imu, motion.frame_times_s)[0]
    chain = icp_chain(localizer, motion, frames, T_gt[0], v0, gravity_mps2)
    xi = [
        se3_log(se3_inv(T_gt[k]) @ m.T_init_world_velo)
        for k, m in enumerate(chain.measurements)
        if k >= 2 and m is not None
    ]
    xi = np.asarray(xi)
    return PredictionError(xi, xi.T @ xi / len(xi))
