"""The simulator's settings (the ``sim`` section of the configuration)."""

from __future__ import annotations

from pydantic import Field

from neucov.sections import _Section


class SimConfig(_Section):
    """Built-in LiDAR simulator: world, drive, sensor and IMU noise.

    ``sequences``: the sequences the pipeline simulates (each name enters the seed, so every
    sequence has its own world, drive and IMU noise); simulate_sequence takes the rest.
    ``n_scans`` scans are simulated at ``scan_rate_hz``; the route is laid out for the distance
    they cover (about n_scans * speed_mps / scan_rate_hz metres). ``speed_mps`` is the mean
    speed (it varies smoothly by about +-30 % around it). ``n_beams``, ``n_azimuth``,
    ``range_noise_m``, ``dropout``: the HDL-64E model (neucov.sim.lidar.Hdl64e). ``imu_*``:
    white noise (per sample) and constant bias magnitude of the OXTS accelerometer (m/s^2) and
    gyroscope (rad/s); the bias gets a random sign on every axis.
    """

    sequences: tuple[str, ...] = ("00",)
    seed: int = 0
    n_scans: int = Field(100, ge=2)
    # KITTI's 10 Hz; a lower rate covers more road with fewer scans (the tests' long drives).
    scan_rate_hz: float = Field(10.0, gt=0)
    speed_mps: float = Field(8.0, gt=0)
    varied_routes: bool = False
    imu_rate_hz: float = Field(100.0, gt=0)
    n_beams: int = Field(64, ge=1)
    n_azimuth: int = Field(2000, ge=8)
    range_noise_m: float = Field(0.02, ge=0)
    dropout: float = Field(0.05, ge=0, lt=1)
    imu_accel_noise_mps2: float = Field(0.05, ge=0)
    imu_gyro_noise_radps: float = Field(0.002, ge=0)
    imu_accel_bias_mps2: float = Field(0.02, ge=0)
    imu_gyro_bias_radps: float = Field(0.0005, ge=0)

    def parameters(self) -> dict[str, float | int]:
        """What a simulated sequence records in its sim_info.json (every field but the
        sequence list), n_scans and seed first."""
        rest = self.model_dump(exclude={"sequences", "n_scans", "seed"})
        return {"n_scans": self.n_scans, "seed": self.seed, **rest}
