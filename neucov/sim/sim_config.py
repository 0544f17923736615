"""The simulator's settings (the ``sim`` section of the configuration)."""

from __future__ import annotations

from pydantic import Field, field_validator, model_validator

from neucov.sections import _Section

#: The most rays per simulated scan (n_beams * n_azimuth): 16 times the HDL-64E's 64 x 2000.
#: At the bound, simulating 2 scans peaked at 0.82 GB resident (5.4 s per scan, 2-core machine).
MAX_RAYS_PER_SCAN = 2_048_000
#: The longest drive, metres (n_scans * speed_mps / scan_rate_hz): the world is laid out along
#: it; KITTI's longest odometry sequence is about 5 km.
MAX_DRIVE_M = 50_000.0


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
    seed: int = Field(0, ge=0)
    # Bounds keep a typo (an extra zero or three) a clear error instead of a MemoryError.
    n_scans: int = Field(100, ge=2, le=100_000)
    # KITTI's 10 Hz; a lower rate covers more road with fewer scans (the tests' long drives).
    scan_rate_hz: float = Field(10.0, gt=0, le=1000)
    speed_mps: float = Field(8.0, gt=0, le=100)
    varied_routes: bool = False
    imu_rate_hz: float = Field(100.0, gt=0, le=10_000)
    n_beams: int = Field(64, ge=1, le=1024)
    n_azimuth: int = Field(2000, ge=8, le=100_000)
    range_noise_m: float = Field(0.02, ge=0)
    dropout: float = Field(0.05, ge=0, lt=1)
    imu_accel_noise_mps2: float = Field(0.05, ge=0)
    imu_gyro_noise_radps: float = Field(0.002, ge=0)
    imu_accel_bias_mps2: float = Field(0.02, ge=0)
    imu_gyro_bias_radps: float = Field(0.0005, ge=0)

    @field_validator("sequences")
    @classmethod
    def _names(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        from neucov.datasets.reader import check_sequence_name
        from neucov.errors import ConfigError

        try:
            return tuple(check_sequence_name(v) for v in value)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None

    @model_validator(mode="after")
    def _bounded(self) -> SimConfig:
        rays = self.n_beams * self.n_azimuth
        if rays > MAX_RAYS_PER_SCAN:
            raise ValueError(
                f"sim.n_beams x sim.n_azimuth = {rays:,} rays per scan; at most "
                f"{MAX_RAYS_PER_SCAN:,} (the ray cast of one scan is held in memory)"
            )
        drive_m = self.n_scans * self.speed_mps / self.scan_rate_hz
        if drive_m > MAX_DRIVE_M:
            raise ValueError(
                f"a drive of {drive_m:,.0f} m (n_scans x speed_mps / scan_rate_hz); at most "
                f"{MAX_DRIVE_M:,.0f} m (the world is built along it)"
            )
        return self

    def parameters(self) -> dict[str, float | int]:
        """What a simulated sequence records in its sim_info.json (every field but the
        sequence list), n_scans and seed first."""
        rest = self.model_dump(exclude={"sequences", "n_scans", "seed"})
        return {"n_scans": self.n_scans, "seed": self.seed, **rest}
