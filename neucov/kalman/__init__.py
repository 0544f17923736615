"""Kalman filter evaluation: IMU motion model + ICP pose corrections, ADE/FDE and NEES.

Modules: linear (generic linear Kalman filter), imu (IMU simulated from ground truth), filter
(error-state EKF: propagation and pose update), run (the filter over a sequence, "ICP only"),
metrics (ADE, FDE, pose error, NEES and its chi-square summary).
"""

from neucov.kalman.filter import (
    FilterStep,
    ImuNoise,
    NavState,
    pose_covariance,
    pose_jacobian,
    propagate,
    update_pose,
)
from neucov.kalman.imu import gravity_world, simulate_imu, velocities_from_poses
from neucov.kalman.linear import GaussianState, KalmanFilter, KalmanUpdate, kf_predict, kf_update
from neucov.kalman.metrics import NeesSummary, ade, fde, nees, nees_summary, pose_error
from neucov.kalman.run import FilterTrajectory, PoseTrajectory, icp_only, run_filter

__all__ = [
    "FilterStep",
    "FilterTrajectory",
    "GaussianState",
    "ImuNoise",
    "KalmanFilter",
    "KalmanUpdate",
    "NavState",
    "NeesSummary",
    "PoseTrajectory",
    "ade",
    "fde",
    "gravity_world",
    "icp_only",
    "kf_predict",
    "kf_update",
    "nees",
    "nees_summary",
    "pose_covariance",
    "pose_error",
    "pose_jacobian",
    "propagate",
    "run_filter",
    "simulate_imu",
    "update_pose",
    "velocities_from_poses",
]
