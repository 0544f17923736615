"""Kalman filter evaluation: IMU motion model + ICP pose corrections, ADE/FDE and NEES.

Modules: linear (generic linear Kalman filter), imu (IMU simulated from ground truth), filter
(error-state EKF: propagation and pose update), run (the filter over a sequence, "ICP only"),
metrics (ADE, FDE, pose error, NEES and its chi-square summary).
"""

from neucov.lazy import lazy_exports

_EXPORTS = {
    "FilterStep": "neucov.kalman.filter",
    "ImuNoise": "neucov.kalman.filter",
    "NavState": "neucov.kalman.filter",
    "pose_covariance": "neucov.kalman.filter",
    "pose_jacobian": "neucov.kalman.filter",
    "propagate": "neucov.kalman.filter",
    "update_pose": "neucov.kalman.filter",
    "MeasuredImuNoise": "neucov.kalman.imu",
    "gravity_world": "neucov.kalman.imu",
    "measured_noise": "neucov.kalman.imu",
    "simulate_imu": "neucov.kalman.imu",
    "velocities_from_poses": "neucov.kalman.imu",
    "GaussianState": "neucov.kalman.linear",
    "KalmanFilter": "neucov.kalman.linear",
    "KalmanUpdate": "neucov.kalman.linear",
    "kf_predict": "neucov.kalman.linear",
    "kf_update": "neucov.kalman.linear",
    "NeesSummary": "neucov.kalman.metrics",
    "covariance_ellipse": "neucov.kalman.metrics",
    "ade": "neucov.kalman.metrics",
    "fde": "neucov.kalman.metrics",
    "nees": "neucov.kalman.metrics",
    "nees_summary": "neucov.kalman.metrics",
    "pose_error": "neucov.kalman.metrics",
    "FilterTrajectory": "neucov.kalman.run",
    "PoseTrajectory": "neucov.kalman.run",
    "icp_only": "neucov.kalman.run",
    "propagate_records": "neucov.kalman.run",
    "run_filter": "neucov.kalman.run",
}


__getattr__ = lazy_exports("neucov.kalman", _EXPORTS, globals())


__all__ = [
    "FilterStep",
    "FilterTrajectory",
    "GaussianState",
    "ImuNoise",
    "KalmanFilter",
    "KalmanUpdate",
    "MeasuredImuNoise",
    "NavState",
    "NeesSummary",
    "PoseTrajectory",
    "ade",
    "fde",
    "gravity_world",
    "icp_only",
    "kf_predict",
    "kf_update",
    "measured_noise",
    "nees",
    "nees_summary",
    "pose_covariance",
    "pose_error",
    "pose_jacobian",
    "propagate",
    "propagate_records",
    "run_filter",
    "simulate_imu",
    "update_pose",
    "velocities_from_poses",
]
