"""The evaluation of one sequence as the list of its stages, and the factory that reads config.

frames -> IMU (motion model) -> prior maps -> strategy covariances -> filters -> metrics
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from neucov.config import KalmanConfig, NeucovConfig, build_config
from neucov.datasets.base import SequenceReader
from neucov.errors import DataError
from neucov.evaluation.localizer import MapLocalizer
from neucov.evaluation.motion import motion_input
from neucov.evaluation.sequence import (
    FilterSettings,
    SequenceEvaluation,
    evaluate_sequence,
)
from neucov.evaluation.strategies import (
    STRATEGIES,
    CovariancePredictor,
    build_strategies,
    load_table_covariances,
    table_strategy,
)
from neucov.icp.base import IcpEngine
from neucov.kalman import ImuNoise
from neucov.store import CovarianceStore


def make_localizer(
    reader: SequenceReader,
    cfg: NeucovConfig,
    engine: IcpEngine | None = None,
    seed: int | None = None,
) -> MapLocalizer:
    """The localizer with generation's local-map settings and ICP engine (reads cfg.local_map,
    its prior-map pose noise, and cfg.icp through neucov.icp.factory.make_engine); ``seed``
    (default cfg.seed, generation's) seeds the mapping-pose noise."""
    from neucov.icp.factory import make_engine

    lm = cfg.local_map
    return MapLocalizer(
        reader,
        engine or make_engine(cfg.icp, cfg.generation.icp_threads),
        n_prev=lm.n_prev,
        n_next=lm.n_next,
        map_voxel_m=lm.map_voxel_m,
        scan_voxel_m=lm.scan_voxel_m,
        normal_radius_m=lm.normal_radius_m,
        normal_max_nn=lm.normal_max_nn,
        edge_policy=lm.edge_policy,
        map_pose_noise_m=lm.pose_noise_m,
        map_pose_noise_rad=float(np.deg2rad(lm.pose_noise_deg)),
        seed=cfg.seed if seed is None else seed,
    )


def evaluation_frames(
    reader: SequenceReader, frame_range: tuple[int, int] | None = None
) -> list[int]:
    """Frames with a pose and a scan, inside the optional inclusive range.

    Raises
    ------
    DataError : fewer than 3 such frames.
    """
    lo, hi = frame_range if frame_range else (min(reader.frames), max(reader.frames))
    frames = [int(f) for f in reader.frames if lo <= f <= hi and reader.has_scan(f)]
    if len(frames) < 3:
        raise DataError(
            f"sequence {reader.sequence}: {len(frames)} frames with a scan in {lo}..{hi}; the "
            "filter needs at least 3",
            reader.root,
        )
    return frames


def evaluate(
    reader: SequenceReader,
    localizer: MapLocalizer,
    *,
    frame_range: tuple[int, int] | None = None,
    strategies: Sequence[str] = STRATEGIES,
    store: CovarianceStore | None = None,
    config_hash: str | None = None,
    engine_name: str | None = None,
    predictor: CovariancePredictor | None = None,
    settings: FilterSettings = FilterSettings(),
    oxts_root: str | Path | None = None,
    use_reader_imu: bool = True,
    sim_imu: dict[str, float] | None = None,
    seed: int = 0,
    regime: str | None = None,
    floor_factors: Sequence[float] = (),
) -> SequenceEvaluation:
    """Evaluate one sequence: ICP only and a filter per strategy. Writes nothing.

    Parameters
    ----------
    reader, localizer : the sequence and ICP against its prior maps (:func:`make_localizer`).
    frame_range : inclusive frame range (default: every frame with a scan).
    strategies : among neucov.evaluation.strategies.STRATEGIES, in the order reported.
    store : the covariance store, for fixed, oracle, hessian and censi.
    config_hash, engine_name : the covariance rows of this config hash and engine.
    predictor : for "predicted" (skipped, with the reason, when None).
    settings : the filter settings and measurement mode.
    oxts_root, use_reader_imu, sim_imu, seed : the IMU source (neucov.evaluation.motion; sim_imu
        holds motion_input's sim_* keyword arguments).
    regime : the start-distribution regime of the configuration; the table's rows and the
        predictor's model (its optional ``regime`` attribute) must have been made under it.
    floor_factors : extra oracle rows ``oracle_floor_x<f>`` with the floor scaled by f (the
        floor's sensitivity row).

    Raises
    ------
    DataError : no IMU and no ground truth, a covariance that is not positive definite (naming
        strategy, sequence and frame), too few frames.
    NeucovError : the predictor failed.
    RegimeMismatchError : the table's rows or the model come from another regime.
    """
    from neucov.generation import check_regime

    if regime is not None and predictor is not None:
        check_regime(
            regime,
            getattr(predictor, "regime", None),
            f"covariance model {getattr(predictor, 'model_uri', type(predictor).__name__)}",
        )
    frames = evaluation_frames(reader, frame_range)
    motion = motion_input(
        reader,
        frames,
        oxts_root=oxts_root,
        use_reader_imu=use_reader_imu,
        seed=seed,
        gravity_mps2=settings.noise.gravity_mps2,
        **(sim_imu or {}),
    )
    measured = localizer.frames_with_map(frames)
    table = (
        None
        if store is None
        else load_table_covariances(store, reader.sequence, config_hash, engine_name)
    )
    if regime is not None and table is not None:
        check_regime(
            regime,
            table.regimes,
            f"covariances table {store.uri('covariances')} ({reader.sequence})",
        )
    floor = settings.floor_variances()
    covariances = build_strategies(strategies, reader.sequence, measured, table, predictor, floor)
    if table is not None:
        for factor in floor_factors:
            oracle = table_strategy("oracle", table, reader.sequence, measured, floor * factor)
            covariances.append(replace(oracle, name=f"oracle_floor_x{factor:g}"))
    ev = evaluate_sequence(reader, frames, localizer, motion, covariances, settings)
    return replace(ev, seed=seed)


@dataclass(frozen=True)
class KalmanOptions:
    """What the `kalman` settings turn into: the filter settings and the IMU source options."""

    settings: FilterSettings
    strategies: tuple[str, ...]
    use_reader_imu: bool
    sim_imu: dict[str, Any]
    values: dict[str, Any]


def kalman_options(kalman: KalmanConfig | Mapping[str, Any] | None = None) -> KalmanOptions:
    """The factory of the evaluation's settings, from the config's `kalman` section (or a dict of
    its keys, validated the same way).

    Raises
    ------
    ConfigError : an unknown key, an unknown strategy or measurement mode (naming the field).
    """
    if not isinstance(kalman, KalmanConfig):
        kalman = build_config({"kalman": dict(kalman or {})}).kalman
    v = kalman.model_dump()
    noise = ImuNoise(
        gyro_noise_radps=v["gyro_noise_radps"],
        accel_noise_mps2=v["accel_noise_mps2"],
        gyro_bias_walk=v["gyro_bias_walk"],
        accel_bias_walk=v["accel_bias_walk"],
        estimate_biases=v["estimate_biases"],
        gravity_mps2=v["gravity_mps2"],
    )
    settings = FilterSettings(
        noise=noise,
        init_sigma_m=v["init_sigma_m"],
        init_sigma_rad=v["init_sigma_rad"],
        init_sigma_mps=v["init_sigma_mps"],
        init_sigma_gyro_bias_radps=v["init_sigma_gyro_bias_radps"],
        init_sigma_accel_bias_mps2=v["init_sigma_accel_bias_mps2"],
        cov_floor_m=v["cov_floor_m"],
        cov_floor_rad=v["cov_floor_rad"],
        measurement_mode=v["measurement_mode"],
        alpha=v["alpha"],
    )
    sim_imu = {
        "sim_accel_noise_mps2": v["sim_imu_accel_noise_mps2"],
        "sim_gyro_noise_radps": v["sim_imu_gyro_noise_radps"],
        "sim_accel_bias_mps2": tuple(v["sim_imu_accel_bias_mps2"]),
        "sim_gyro_bias_radps": tuple(v["sim_imu_gyro_bias_radps"]),
    }
    return KalmanOptions(settings, tuple(v["strategies"]), bool(v["use_reader_imu"]), sim_imu, v)
