"""The Kalman filter evaluation's settings (the ``kalman`` section of the configuration).

The section is flat in the YAML profiles; its IMU noise model is the filter's own
(neucov.kalman.filter.ImuNoise, inherited, so every field is declared once), and the derived
objects (the measurement floor, the initial covariance) are methods.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from neucov.kalman.filter import ImuNoise
from neucov.sections import _Section

#: How the filters get their ICP measurements (neucov.evaluation.sequence explains both).
MeasurementMode = Literal["shared", "closed_loop"]
#: The measurement covariances a filter can be fed (neucov.evaluation.strategies builds them).
Strategy = Literal[
    "fixed", "fixed_test_mean", "fixed_predicted", "predicted", "predicted_uncalibrated",
    "untrained", "oracle_own_map", "oracle_other_draws", "hessian", "censi", "hessian_icp",
    "censi_icp", "regrid_icp",
]  # fmt: skip


#: Strategy names of configurations stored before a rename -> today's (``oracle`` knew the
#: filter's own map error).
RENAMED_STRATEGIES = {"oracle": "oracle_own_map"}


class _Measurements(_Section):
    """The kalman section's first keys: which measurements, which strategies, how many seeds."""

    measurement_mode: MeasurementMode = "shared"
    strategies: tuple[Strategy, ...] = (
        "fixed", "fixed_test_mean", "untrained", "predicted", "oracle_own_map",
        "oracle_other_draws", "hessian", "censi",
    )  # fmt: skip
    seeds: tuple[int, ...] = ()

    @field_validator("strategies", mode="before")
    @classmethod
    def _renamed(cls, value):
        # A configuration the configs table stored before a rename still builds.
        if isinstance(value, list | tuple):
            return type(value)(RENAMED_STRATEGIES.get(v, v) for v in value)
        return value


# The bases come in this order so the section's keys keep their order in a dump (the configs
# table stores the configuration's JSON): _Measurements' fields, ImuNoise's, then the rest.
class KalmanConfig(ImuNoise, _Measurements):
    """Kalman filter evaluation: measurement mode, strategies, IMU noise model, initial
    uncertainty, and the floor added to every measurement covariance (neucov.evaluation).

    ``measurement_mode``: "shared" or "closed_loop" (neucov.evaluation.sequence).
    ``seeds``: repetitions of every evaluated sequence (the seed of an IMU simulated from ground
    truth, `use_reader_imu: false`); empty means the config seed alone. Table 3 reports each
    strategy's mean over sequences x seeds with a 95% t-interval.
    The IMU noise model the filter assumes (gyro_noise_radps ... gravity_mps2): ImuNoise.
    ``init_sigma_*``: standard deviations of the initial position, rotation, velocity and bias
    errors; the filter starts at the ground-truth pose and velocity (biases: estimate_biases).
    ``cov_floor_m``, ``cov_floor_rad``: standard deviations of the floor added to every
    strategy's measurement covariance (neucov.evaluation.strategies explains why); 0 disables it.
    ``floor_sensitivity``: factors of the floor for extra rows of the oracle_own_map strategy
    (``oracle_own_map_floor_x<f>``, e.g. (0.1, 10.0)), so a reader sees how much the floor
    decides. ``covariance_scale``: strategy
    -> a factor on its covariances before the floor (default 1), a filter setting to choose on
    a validation sequence like the IMU noise (a covariance that describes ICP's error is not the
    one a filter with white measurement noise does best with when the errors are correlated
    from scan to scan). ``regrid_residual``: the share of the fixed covariance the ``regrid_icp``
    strategy adds to the shifted grids' covariance (neucov.generation.regrid; its grid phases are
    local_map.grid_shifts; the share is chosen on training drives, scripts/voxel_grids.py).
    ``alpha``: significance level of
    the NEES and NIS chi-square bounds. ``use_reader_imu``: False forces an IMU simulated from
    ground truth even when the reader has records; ``sim_imu_*``: that IMU's white noise (per
    record) and constant biases, body frame (neucov.evaluation.motion). The prior map's pose
    noise is local_map.pose_noise_m / pose_noise_deg.
    """

    init_sigma_m: float = Field(0.05, gt=0)
    init_sigma_rad: float = Field(0.005, gt=0)
    init_sigma_mps: float = Field(0.1, gt=0)
    init_sigma_gyro_bias_radps: float = Field(1e-3, gt=0)
    init_sigma_accel_bias_mps2: float = Field(0.05, gt=0)
    cov_floor_m: float = Field(0.01, ge=0)
    cov_floor_rad: float = Field(0.001, ge=0)
    floor_sensitivity: tuple[float, ...] = ()
    covariance_scale: dict[Strategy, float] = Field(default_factory=dict)
    regrid_residual: float = Field(0.25, ge=0)
    alpha: float = Field(0.05, gt=0, lt=1)
    use_reader_imu: bool = True
    sim_imu_accel_noise_mps2: float = Field(0.05, ge=0)
    sim_imu_gyro_noise_radps: float = Field(0.002, ge=0)
    sim_imu_accel_bias_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sim_imu_gyro_bias_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def floor_variances(self) -> np.ndarray:
        """(6,) the floor's variances, [u; omega]."""
        return np.square([self.cov_floor_m] * 3 + [self.cov_floor_rad] * 3)

    def P_init(self) -> np.ndarray:
        """(dim, dim) initial error covariance, order dp, dtheta, dv[, dbg, dba]."""
        sig = [self.init_sigma_m] * 3 + [self.init_sigma_rad] * 3 + [self.init_sigma_mps] * 3
        if self.estimate_biases:
            sig += [self.init_sigma_gyro_bias_radps] * 3 + [self.init_sigma_accel_bias_mps2] * 3
        return np.diag(np.square(sig))

    @property
    def noise(self) -> ImuNoise:
        """The filter's IMU noise model alone (the section is one; this drops the other keys)."""
        return ImuNoise.model_validate(self.model_dump(include=set(ImuNoise.model_fields)))
