"""The evaluation of one sequence as the list of its stages, and the factory that reads config.

frames -> IMU (motion model) -> prior maps -> strategy covariances -> filters -> metrics
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from neucov.config import NeucovConfig
from neucov.datasets.reader import SequenceReader
from neucov.errors import DataError
from neucov.evaluation.localizer import MapLocalizer
from neucov.evaluation.motion import motion_input
from neucov.evaluation.sequence import (
    PreparedSequence,
    SequenceEvaluation,
    filter_sequence,
    prepare_sequence,
)
from neucov.evaluation.strategies import (
    FLOOR_ROW_PREFIX,
    CovariancePredictor,
    build_strategies,
    load_table_covariances,
    scale_strategy,
    table_strategy,
)
from neucov.icp.engine import IcpEngine
from neucov.kalman.kalman_config import KalmanConfig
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

    return MapLocalizer(
        reader,
        engine or make_engine(cfg.icp, cfg.generation.icp_threads),
        cfg.local_map,
        cfg.seed if seed is None else seed,
        cfg.icp.max_correspondence_m,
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


def prepare(
    reader: SequenceReader,
    localizer: MapLocalizer,
    settings: KalmanConfig = KalmanConfig(),
    *,
    frame_range: tuple[int, int] | None = None,
    strategies: Sequence[str] | None = None,
    store: CovarianceStore | None = None,
    config_hash: str | None = None,
    engine_name: str | None = None,
    predictor: CovariancePredictor | None = None,
    oxts_root: str | Path | None = None,
    seed: int = 0,
    regime: str | None = None,
    map_draws: int | None = None,
) -> PreparedSequence:
    """Everything the filters of one sequence share (the ICP chain, the strategies'
    covariances), ready for neucov.evaluation.sequence.filter_sequence; :func:`evaluate` is this
    followed by the filters. Writes nothing.

    Parameters
    ----------
    reader, localizer : the sequence and ICP against its prior maps (:func:`make_localizer`).
    settings : the kalman section: the filter settings, the measurement mode, the IMU source
        (use_reader_imu, sim_imu_*; neucov.evaluation.motion), the strategies and the floor
        factors of the extra oracle rows ``oracle_own_map_floor_x<f>`` (floor_sensitivity).
    frame_range : inclusive frame range (default: every frame with a scan).
    strategies : among neucov.evaluation.strategies.STRATEGIES, in the order reported (default
        settings.strategies).
    store : the covariance store, for fixed (its training split), fixed_test_mean, the oracles,
        hessian and censi; its trials table for oracle_other_draws.
    config_hash, engine_name : the covariance rows of this config hash and engine.
    predictor : for "predicted" (skipped, with the reason, when None).
    oxts_root, seed : where the raw drive's extrinsic lies; the seed of a simulated IMU.
    regime : the start-distribution regime of the configuration; the table's rows and the
        predictor's model (its optional ``regime`` attribute) must have been made under it.
    map_draws : the configuration's local_map.map_draws, which tells each trial's map draw
        (oracle_other_draws; skipped, with the reason, when None).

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
    if strategies is None:
        strategies = settings.strategies
    motion = motion_input(reader, frames, settings, oxts_root=oxts_root, seed=seed)
    measured = localizer.frames_with_map(frames)
    table = (
        None
        if store is None
        else load_table_covariances(store, reader.sequence, config_hash, engine_name, map_draws)
    )
    if regime is not None and table is not None:
        check_regime(
            regime,
            table.regimes,
            f"covariances table {store.uri('covariances')} ({reader.sequence})",
        )
    floor = settings.floor_variances()
    residual = settings.regrid_residual if localizer.settings.grid_shifts else None
    built = build_strategies(
        strategies, reader.sequence, measured, table, predictor, floor, residual
    )
    scales = settings.covariance_scale
    covariances = [
        scale_strategy(s, scales.get(s.name, 1.0), reader.sequence, measured, floor) for s in built
    ]
    if table is not None:
        for factor in settings.floor_sensitivity:
            oracle = table_strategy(
                "oracle_own_map", table, reader.sequence, measured, floor * factor
            )
            covariances.append(replace(oracle, name=f"{FLOOR_ROW_PREFIX}{factor:g}"))
    return prepare_sequence(reader, frames, localizer, motion, covariances, settings)


def evaluate(
    reader: SequenceReader,
    localizer: MapLocalizer,
    settings: KalmanConfig = KalmanConfig(),
    *,
    seed: int = 0,
    **inputs: Any,
) -> SequenceEvaluation:
    """Evaluate one sequence: ICP only and a filter per strategy. Writes nothing.

    Arguments as in :func:`prepare` (frame_range, strategies, store, config_hash, engine_name,
    predictor, oxts_root, regime, by keyword).
    """
    prepared = prepare(reader, localizer, settings, seed=seed, **inputs)
    return replace(filter_sequence(prepared, settings), seed=seed)
