"""The one configuration tree of neucov (pydantic, extra="forbid").

Profiles live in data_catalog.yaml under ``profiles:``; `load_config(profile, overrides)` builds a
validated tree from one. Only factories read this tree; library functions take plain numbers.
`result_hash()` hashes exactly the parameters that change a result, so a covariance row records
which settings produced it.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from neucov.errors import ConfigError


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SimConfig(_Section):
    """Built-in LiDAR simulator: world, drive, sensor and IMU noise.

    ``sequences``: the sequences the pipeline simulates (each name enters the seed, so every
    sequence has its own world, drive and IMU noise); the other fields are simulate_sequence's
    keyword arguments.
    """

    sequences: tuple[str, ...] = ("00",)
    seed: int = 0
    n_scans: int = Field(100, ge=2)
    # KITTI's 10 Hz; the demo profile drives at 2 Hz so 120 scans cover 600 m, enough for a
    # tunnel and a field long enough to be degenerate (the sensor sees 120 m).
    scan_rate_hz: float = Field(10.0, gt=0)
    speed_mps: float = Field(8.0, gt=0)
    n_beams: int = Field(64, ge=1)
    n_azimuth: int = Field(2000, ge=8)
    range_noise_m: float = Field(0.02, ge=0)
    dropout: float = Field(0.05, ge=0, lt=1)
    imu_accel_noise_mps2: float = Field(0.05, ge=0)
    imu_gyro_noise_radps: float = Field(0.002, ge=0)
    imu_accel_bias_mps2: float = Field(0.02, ge=0)
    imu_gyro_bias_radps: float = Field(0.0005, ge=0)


class LocalMapConfig(_Section):
    """Local map of a reference scan (paper: 20 previous, 10 next, 1 m map, 0.1 m scan).

    ``pose_noise_m`` / ``pose_noise_deg``: the map is a prior map built from a noisy mapping
    trajectory (neucov.generation.localmap.mapping_pose), not from ground truth; generation and the
    Kalman filter's localizer build the same map, so the covariance describes ICP against the
    map the filter uses. 0 (the paper) builds maps from ground truth.
    """

    n_prev: int = Field(20, ge=0)
    n_next: int = Field(10, ge=0)
    map_voxel_m: float = Field(1.0, gt=0)
    scan_voxel_m: float = Field(0.1, gt=0)
    normal_radius_m: float = Field(3.0, gt=0)
    normal_max_nn: int = Field(30, ge=3)
    edge_policy: Literal["skip", "partial"] = "skip"
    pose_noise_m: float = Field(0.0, ge=0)
    pose_noise_deg: float = Field(0.0, ge=0)


class PerturbationConfig(_Section):
    """Initial-pose perturbation xi ~ N(0, diag(sigma^2)); order x, y, z, roll, pitch, yaw.

    ``regime`` names what the start distribution stands for (DESIGN.md, "Start-distribution
    regimes"): "paper" is the paper's recovery from a far start (1 m / 5 deg, wrong minima
    included), "deployment" is the filter's own one-step prediction error (a few centimetres,
    `neucov.generation.regime.measure_prediction_error` measures it). The name is hashed with the sigmas, so
    each regime has its own config hash, and stages refuse to mix regimes.

    A trial counts as a wrong minimum when its final error exceeds ``wrong_minimum_m`` in
    translation or ``wrong_minimum_deg`` in rotation (norms of the twist's halves); the
    covariances table stores the covariance of the other (converged) trials beside the paper's Y
    and the fraction of wrong minima as ``p_wrong_minimum``.
    """

    regime: Literal["paper", "deployment"] = "paper"
    n_trials: int = Field(1000, ge=2)
    sigma_m: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sigma_deg: tuple[float, float, float] = (5.0, 5.0, 5.0)
    wrong_minimum_m: float = Field(0.5, gt=0)
    wrong_minimum_deg: float = Field(2.0, gt=0)

    @field_validator("sigma_m", "sigma_deg")
    @classmethod
    def _non_negative(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(s) for s in v):
            raise ValueError(f"standard deviations must be finite, got {v}")
        if any(s < 0 for s in v):
            raise ValueError(f"standard deviations must be >= 0, got {v}")
        return v


class IcpConfig(_Section):
    """Point-to-plane ICP (the reference is Open3D's registration_icp).

    The paper does not give the maximum correspondence distance. 1 m (the map voxel size) is
    used: at 2 m, scan points on surfaces the map lacks pair with wrong map points and bias the
    minimum itself (measured on the simulator's sparse street, 0.6 m off from the truth even when
    ICP starts at the truth), while at 1 m the minimum stays within centimetres and trials that
    start too far off show up in `frac_off` instead.
    """

    engine: Literal["open3d", "fast"] = "open3d"
    max_correspondence_m: float = Field(1.0, gt=0)
    max_iterations: int = Field(30, ge=1)
    relative_fitness: float = Field(1e-6, ge=0)
    relative_rmse: float = Field(1e-6, ge=0)


class SplitConfig(_Section):
    """Disjoint train/validation/test selection of reference scans (`neucov.generation.splits`).

    ``mode``: "random" is the paper's random frame split (leaks: neighbours share geometry);
    "sequence" holds out whole sequences (``val_sequences``, ``test_sequences``, or a seeded
    choice in proportion to the counts); "block" cuts every sequence into contiguous blocks of
    ``block_frames`` frames, assigned to splits at random in proportion to the counts, with a
    buffer of at least the local-map window (``buffer_frames``, default n_prev + n_next) left
    out between blocks of different splits; "leak_free" is "sequence" when the dataset has
    several sequences and "block" otherwise. The counts are caps (scaled down to what exists).
    """

    mode: Literal["random", "sequence", "block", "leak_free"] = "random"
    seed: int = 0
    n_train: int = Field(10_000, ge=0)
    n_val: int = Field(2_500, ge=0)
    n_test: int = Field(5_000, ge=0)
    val_sequences: tuple[str, ...] = ()
    test_sequences: tuple[str, ...] = ()
    block_frames: int = Field(20, ge=1)
    buffer_frames: int | None = Field(None, ge=0)


class GenerationConfig(_Section):
    """How the dataset job runs (does not change results, so not hashed: the tables end with
    the same rows whatever the shard size, runner or retries)."""

    shard_size: int = Field(8, ge=1)
    task_runner: Literal["threads", "processes", "dask", "ray", "sequential"] = "processes"
    max_workers: int = Field(2, ge=1)
    dask_address: str | None = None
    ray_address: str | None = None
    retries: int = Field(2, ge=0)
    retry_delay_s: float = Field(2.0, ge=0)
    icp_threads: int = Field(1, ge=1)
    store_trials: bool = True
    # A shard task still running after this is failed (and retried): a hung worker does not
    # hold a deployment's concurrency slot for ever. The paper's 1000 trials take 3-6 min per
    # scan per core, so the default covers 16-scan shards with room to spare. Enforced by
    # Prefect for the process and Ray runners only (a worker thread cannot be interrupted).
    shard_timeout_s: float = Field(4 * 3600.0, gt=0)


class ModelConfig(_Section):
    """Covariance network: backbone, size and the scan reduction it is fed.

    ``size`` picks the widths (`neucov.learning.model` holds the tables): "paper" is the
    official Cylinder3D (w = 32, 480 x 360 x 32 grid) or PointNet++ SSG with 3 levels, "small"
    trains in minutes on a CPU, "tiny" is for tests. ``covariance_from`` is Cylinder3D's level
    the head pools ("bottleneck" skips the decoder, about 2.5x faster). ``n_points`` is the
    fixed point count of a PointNet++ input (scans are sub-sampled or padded to it).
    """

    backbone: Literal["cylinder3d", "pointnet2"] = "cylinder3d"
    size: Literal["tiny", "small", "paper"] = "paper"
    covariance_from: Literal["decoder", "bottleneck"] = "decoder"
    scan_voxel_m: float = Field(0.1, ge=0)
    n_points: int = Field(16384, ge=16)


class TrainConfig(_Section):
    """Training of the covariance model and of the segmentation pre-training.

    Loss: alpha * KL + beta * Huber_delta (paper: alpha 0.1, beta 0.9). ``samples_per_epoch``
    draws with replacement; 0 means the size of the training split. ``sampling``: "paper" draws
    with probability proportional to max |Y_ij|, "tempered" proportional to max |Y_ij|^gamma
    (``sampling_gamma``) mixed with the uniform law (``sampling_uniform_mix``), "uniform" gives
    every scan the same weight; the effective sample size of the weights is logged.
    ``patience`` epochs without a better validation KL stop the run.
    ``init_from`` is an MLflow model URI or a checkpoint path whose backbone weights start the
    run. ``num_threads`` 0 leaves torch's default. ``table_version`` reads the covariances table
    as it was at that Delta version (None: the newest; the version read is logged either way).
    """

    seed: int = 0
    epochs: int = Field(30, ge=1)
    batch_size: int = Field(8, ge=1)
    samples_per_epoch: int = Field(0, ge=0)
    sampling: Literal["paper", "tempered", "uniform"] = "paper"
    sampling_gamma: float = Field(0.5, ge=0)
    sampling_uniform_mix: float = Field(0.0, ge=0, le=1)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    alpha: float = Field(0.1, ge=0)
    beta: float = Field(0.9, ge=0)
    huber_delta: float = Field(1.0, gt=0)
    patience: int = Field(5, ge=1)
    augment: bool = True
    max_translation_m: float = Field(2.0, ge=0)
    max_yaw_deg: float = Field(180.0, ge=0, le=180)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    num_threads: int = Field(0, ge=0)
    init_from: str | None = None
    table_version: int | None = Field(None, ge=0)
    n_plot_scans: int = Field(3, ge=0)
    pretrain_epochs: int = Field(10, ge=1)
    pretrain_lr: float = Field(1e-3, gt=0)
    pretrain_val_frac: float = Field(0.2, ge=0, lt=1)


class KalmanConfig(_Section):
    """Kalman filter evaluation: measurement mode, strategies, IMU noise model, initial
    uncertainty, and the floor added to every measurement covariance (neucov.evaluation).

    ``seeds``: repetitions of every evaluated sequence (the seed of an IMU simulated from ground
    truth, `use_reader_imu: false`); empty means the config seed alone. Table 3 reports each
    strategy's mean over sequences x seeds with a 95% t-interval.
    ``floor_sensitivity``: factors of the floor for extra rows of the oracle strategy (e.g.
    (0.1, 10.0)), so a reader sees how much the floor decides. The prior map's pose noise is
    local_map.pose_noise_m / pose_noise_deg.
    """

    measurement_mode: Literal["shared", "closed_loop"] = "shared"
    strategies: tuple[
        Literal["fixed", "fixed_predicted", "predicted", "oracle", "hessian", "censi"], ...
    ] = ("fixed", "predicted", "oracle", "hessian", "censi")  # fmt: skip
    seeds: tuple[int, ...] = ()
    gyro_noise_radps: float = Field(0.01, ge=0)
    accel_noise_mps2: float = Field(0.3, ge=0)
    estimate_biases: bool = False
    gyro_bias_walk: float = Field(1e-5, ge=0)
    accel_bias_walk: float = Field(1e-4, ge=0)
    gravity_mps2: float = Field(9.80665, gt=0)
    init_sigma_m: float = Field(0.05, gt=0)
    init_sigma_rad: float = Field(0.005, gt=0)
    init_sigma_mps: float = Field(0.1, gt=0)
    init_sigma_gyro_bias_radps: float = Field(1e-3, gt=0)
    init_sigma_accel_bias_mps2: float = Field(0.05, gt=0)
    cov_floor_m: float = Field(0.01, ge=0)
    cov_floor_rad: float = Field(0.001, ge=0)
    floor_sensitivity: tuple[float, ...] = ()
    alpha: float = Field(0.05, gt=0, lt=1)
    use_reader_imu: bool = True
    sim_imu_accel_noise_mps2: float = Field(0.05, ge=0)
    sim_imu_gyro_noise_radps: float = Field(0.002, ge=0)
    sim_imu_accel_bias_mps2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sim_imu_gyro_bias_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)


class NeucovConfig(_Section):
    """Root of the configuration tree."""

    profile: str = "default"
    seed: int = 0
    sim: SimConfig = SimConfig()
    local_map: LocalMapConfig = LocalMapConfig()
    perturbation: PerturbationConfig = PerturbationConfig()
    icp: IcpConfig = IcpConfig()
    split: SplitConfig = SplitConfig()
    generation: GenerationConfig = GenerationConfig()
    kalman: KalmanConfig = KalmanConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()

    def result_hash(self) -> str:
        """16 hex digits over the parameters that change a covariance row (engine excluded: the
        engine is its own column so two engines' rows for the same settings can be compared).

        The split settings are in: they decide the row's `split` column, so rows of one hash
        always come from one split plan."""
        relevant = {
            "seed": self.seed,
            "local_map": self.local_map.model_dump(mode="json"),
            "perturbation": self.perturbation.model_dump(mode="json"),
            "icp": self.icp.model_dump(mode="json", exclude={"engine"}),
            "split": self.split.model_dump(mode="json"),
        }
        return stable_hash(relevant)

    def sim_kwargs(self) -> dict[str, Any]:
        """simulate_sequence's keyword arguments (the sim section without its sequence list)."""
        return self.sim.model_dump(exclude={"sequences"})

    def to_json(self) -> str:
        return self.model_dump_json()


def stable_hash(obj: Any) -> str:
    """Hash of a JSON-serialisable object, independent of key order and of the Python process."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def deep_update(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_update(out[key], value)
        else:
            out[key] = value
    return out


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """["icp.max_iterations=10", "perturbation.n_trials=50"] -> nested dict of YAML values."""
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. icp.max_iterations=10")
        key, raw = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def build_config(values: dict[str, Any]) -> NeucovConfig:
    """Validate a nested dict; an invalid value is rejected with the dotted name of its field."""
    from pydantic import ValidationError

    try:
        return NeucovConfig.model_validate(values)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            lines.append(f"{loc}: {err['msg']} (got {err.get('input')!r})")
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(lines)) from None
