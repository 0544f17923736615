"""The Kalman filter evaluation of one sequence: ICP measurements, one filter per strategy, metrics.

Measurement modes:

- "shared" (default): the measurements are computed once. ICP of scan k starts from the previous
  ICP pose propagated one step with the IMU (dead reckoning: the previous pose and a velocity
  from the last two ICP positions, corrected by the IMU's acceleration over that interval). This
  chain is the "ICP only" trajectory, and every covariance strategy is fused on these very same
  measurements, so the strategies differ only in the covariance they give the filter.
- "closed_loop": each strategy's filter starts ICP of scan k from its own predicted pose (the
  method's text read literally), so each strategy gets its own measurements. The filter is run
  online and then once more through neucov.kalman.run_filter on the measurements it collected,
  which repeats the same arithmetic and returns the full FilterTrajectory.

Frames without a local map (edge policy "skip" near the ends) get no measurement: the filter
only propagates there, and the ICP-only chain keeps its dead-reckoned prediction.

Frames: the filter's body is the IMU, T_world_imu = T_world_velo @ T_velo_imu; measurements and
their covariances move there with the adjoint, and the results move back to the LiDAR frame,
where ground truth and the metrics live. All twists are [u; omega].
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import get_args

import numpy as np

from neucov.datasets.reader import SequenceReader
from neucov.errors import DataError, NeucovError
from neucov.evaluation.fusion import closed_loop_measurements, fuse, icp_chain
from neucov.evaluation.localizer import MapLocalizer
from neucov.evaluation.motion import MotionInput
from neucov.evaluation.strategies import StrategyCovariances, at_icp_result
from neucov.kalman import (
    NeesSummary,
    ade,
    fde,
    nees,
    nees_summary,
    pose_error,
    velocities_from_poses,
)
from neucov.kalman.kalman_config import KalmanConfig, MeasurementMode

MEASUREMENT_MODES: tuple[str, ...] = get_args(MeasurementMode)


@dataclass(frozen=True)
class StrategyResult:
    """One strategy's filter over the sequence, or why it was skipped.

    strategy : "icp_only" or a strategy of neucov.evaluation.strategies (or a floor row).
    poses : (F, 4, 4) estimated T_world_velo (None when skipped).
    pose_covariances : (F, 6, 6) covariances the filter claims, LiDAR frame, [u; omega] (NaN for
        ICP only, which claims none).
    measurement_covariances : (F, 6, 6) the Sigma given to the filter, LiDAR frame; NaN where a
        frame had no measurement (and for ICP only).
    measurements : (F, 4, 4) the ICP poses it used (identical across strategies in shared mode);
        NaN where a frame had no measurement.
    ade_m, fde_m : metres. nees, nis : chi-square summaries (None for ICP only).
    """

    strategy: str
    poses: np.ndarray | None = None
    pose_covariances: np.ndarray | None = None
    measurement_covariances: np.ndarray | None = None
    measurements: np.ndarray | None = None
    ade_m: float = float("nan")
    fde_m: float = float("nan")
    nees: NeesSummary | None = None
    nis: NeesSummary | None = None
    skipped: str | None = None


@dataclass(frozen=True)
class SequenceEvaluation:
    """The evaluation of one sequence.

    frames : (F,) evaluated frames; times_s : (F,); T_gt : (F, 4, 4) T_world_velo.
    measured : (F,) bool, frames that have a local map (a measurement).
    results : ICP only first, then the strategies in the order asked.
    imu_source, extrinsic_source, level_source : where the IMU records, T_velo_imu and the
        filter's level frame came from (neucov.evaluation.motion.MotionInput).
    """

    sequence: str
    frames: np.ndarray
    times_s: np.ndarray
    T_gt: np.ndarray
    measured: np.ndarray
    results: tuple[StrategyResult, ...]
    imu_source: str
    extrinsic_source: str
    measurement_mode: str
    seconds: float
    seed: int = 0
    level_source: str = "world frame taken as level"

    def result(self, strategy: str) -> StrategyResult:
        for r in self.results:
            if r.strategy == strategy:
                return r
        raise KeyError(f"no strategy {strategy!r}; have {[r.strategy for r in self.results]}")


def _metrics(
    strategy: str,
    T_est_velo: np.ndarray,
    P_velo: np.ndarray | None,
    nis_values: np.ndarray | None,
    T_gt: np.ndarray,
    alpha: float,
    **arrays: np.ndarray,
) -> StrategyResult:
    p_est, p_gt = T_est_velo[:, :3, 3], T_gt[:, :3, 3]
    nees_s = nis_s = None
    if P_velo is not None:
        nees_s = nees_summary(nees(pose_error(T_est_velo, T_gt), P_velo), 6, alpha)
    if nis_values is not None and np.isfinite(nis_values).any():
        nis_s = nees_summary(nis_values[np.isfinite(nis_values)], 6, alpha)
    return StrategyResult(
        strategy=strategy,
        poses=T_est_velo,
        pose_covariances=P_velo if P_velo is not None else np.full((len(T_gt), 6, 6), np.nan),
        ade_m=ade(p_est, p_gt),
        fde_m=fde(p_est, p_gt),
        nees=nees_s,
        nis=nis_s,
        **arrays,
    )


def _filter(
    strategy: StrategyCovariances,
    meas_velo: np.ndarray,
    sig_velo: np.ndarray,
    motion: MotionInput,
    T_gt: np.ndarray,
    v_init: np.ndarray,
    settings: KalmanConfig,
) -> StrategyResult:
    has = np.isfinite(sig_velo).all(axis=(1, 2))
    poses, covs, nis = fuse(
        meas_velo, sig_velo, motion, T_gt[0], v_init, settings.P_init(), settings.noise
    )
    return _metrics(
        strategy.name,
        poses,
        covs,
        nis,
        T_gt,
        settings.alpha,
        measurement_covariances=sig_velo,
        measurements=np.where(has[:, None, None], meas_velo, np.nan),
    )


@dataclass(frozen=True)
class PreparedSequence:
    """What every filter run over one sequence shares, computed once by :func:`prepare_sequence`:
    ground truth, the ICP-only chain and each strategy's measurement covariances (in shared
    mode, those computed online are already evaluated at the chain's ICP results). Filters with
    other settings (the IMU noise of neucov.evaluation.tuning) run on it without repeating ICP.

    strategies : the strategies as given; sigmas : per strategy, (F, 6, 6) measurement
        covariances (NaN where a frame is not measured; in closed loop only the marks of the
        measured frames), or None when skipped; covariance_at : per strategy, the online closed
        form at an ICP result, or None.
    prepare_s : seconds the preparation took.
    """

    reader: SequenceReader
    frames: np.ndarray
    times_s: np.ndarray
    T_gt: np.ndarray
    v_init: np.ndarray
    measured: np.ndarray
    localizer: MapLocalizer
    motion: MotionInput
    chain_poses: np.ndarray
    shared: np.ndarray
    strategies: tuple[StrategyCovariances, ...]
    sigmas: tuple[np.ndarray | None, ...]
    covariance_at: tuple[Callable[..., np.ndarray] | None, ...]
    measurement_mode: str
    prepare_s: float


def prepare_sequence(
    reader: SequenceReader,
    frames: Sequence[int],
    localizer: MapLocalizer,
    motion: MotionInput,
    strategies: Sequence[StrategyCovariances],
    settings: KalmanConfig = KalmanConfig(),
) -> PreparedSequence:
    """Check the inputs, run the ICP-only chain and gather each strategy's covariances
    (arguments as in :func:`evaluate_sequence`, which is this followed by
    :func:`filter_sequence`)."""
    t0 = time.perf_counter()
    frames = [int(f) for f in frames]
    if settings.measurement_mode not in MEASUREMENT_MODES:
        raise NeucovError(
            f"measurement_mode must be one of {MEASUREMENT_MODES}, "
            f"got {settings.measurement_mode!r}"
        )
    imu_frames = [int(f) for f in np.asarray(motion.imu.frames)[motion.rows]]
    if len(frames) < 3 or imu_frames != frames:
        raise DataError(
            f"sequence {reader.sequence}: need >= 3 frames with an IMU record at each; frames "
            f"{frames[:3]}..., IMU frames {imu_frames[:3]}...",
            reader.root,
        )
    try:
        T_gt = np.stack([reader.pose(f) for f in frames])
    except NeucovError as exc:
        raise DataError(
            f"sequence {reader.sequence}: the evaluation needs ground truth ({exc})", reader.root
        ) from exc
    times = motion.frame_times_s
    v_init = velocities_from_poses(T_gt @ motion.T_velo_imu, times)[0]
    measured = np.array([localizer.has_map(f) for f in frames])
    if not measured.any():
        raise DataError(
            f"sequence {reader.sequence}: no evaluated frame has a local map", reader.root
        )
    idx = np.flatnonzero(measured)

    chain = icp_chain(localizer, motion, frames, T_gt[0], v_init, settings.noise.gravity_mps2)
    closed_loop = settings.measurement_mode == "closed_loop"
    sigmas: list[np.ndarray | None] = []
    online_forms: list[Callable[..., np.ndarray] | None] = []
    for strategy in strategies:
        online = strategy.at_icp_result is not None
        covariance_at = None
        if strategy.covariances is None and not online:
            sigmas.append(None)
            online_forms.append(None)
            continue
        sig_velo = np.full((len(frames), 6, 6), np.nan)
        if online:
            covariance_at = partial(
                at_icp_result, strategy, localizer.closed_form, reader.sequence,
                map_input=localizer.map_input,
            )  # fmt: skip
            # Closed loop computes them at its own measurements; here they only mark the frames.
            sig_velo[idx] = (
                np.eye(6) if closed_loop else [covariance_at(chain.measurements[k]) for k in idx]
            )
        else:
            if np.shape(strategy.covariances) != (len(idx), 6, 6):
                raise DataError(
                    f"strategy {strategy.name!r}, sequence {reader.sequence}: expected "
                    f"covariances ({len(idx)}, 6, 6) for the frames with a map, "
                    f"got {np.shape(strategy.covariances)}"
                )
            sig_velo[idx] = strategy.covariances
        sigmas.append(sig_velo)
        online_forms.append(covariance_at)
    return PreparedSequence(
        reader=reader,
        frames=np.asarray(frames),
        times_s=times,
        T_gt=T_gt,
        v_init=v_init,
        measured=measured,
        localizer=localizer,
        motion=motion,
        chain_poses=chain.poses,
        shared=chain.measured_poses,
        strategies=tuple(strategies),
        sigmas=tuple(sigmas),
        covariance_at=tuple(online_forms),
        measurement_mode=settings.measurement_mode,
        prepare_s=time.perf_counter() - t0,
    )


def filter_sequence(
    prepared: PreparedSequence, settings: KalmanConfig = KalmanConfig()
) -> SequenceEvaluation:
    """ICP only and one filter per strategy on a prepared sequence, with these filter settings
    (its measurement mode must be the one it was prepared in)."""
    t0 = time.perf_counter()
    if settings.measurement_mode != prepared.measurement_mode:
        raise NeucovError(
            f"sequence {prepared.reader.sequence} was prepared for measurement mode "
            f"{prepared.measurement_mode!r}, not {settings.measurement_mode!r}"
        )
    T_gt, motion, shared = prepared.T_gt, prepared.motion, prepared.shared
    results = [
        _metrics(
            "icp_only", prepared.chain_poses, None, None, T_gt, settings.alpha, measurements=shared
        )
    ]
    for strategy, sig_velo, covariance_at in zip(
        prepared.strategies, prepared.sigmas, prepared.covariance_at, strict=True
    ):
        if sig_velo is None:
            results.append(StrategyResult(strategy.name, skipped=strategy.skipped))
            continue
        meas = shared
        if settings.measurement_mode == "closed_loop":
            meas, sig_velo = closed_loop_measurements(
                prepared.localizer,
                motion,
                prepared.frames,
                sig_velo,
                T_gt[0],
                prepared.v_init,
                settings.P_init(),
                settings.noise,
                covariance_at,
            )
        results.append(_filter(strategy, meas, sig_velo, motion, T_gt, prepared.v_init, settings))
    return SequenceEvaluation(
        sequence=prepared.reader.sequence,
        frames=prepared.frames,
        times_s=prepared.times_s,
        T_gt=T_gt,
        measured=prepared.measured,
        results=tuple(results),
        imu_source=motion.imu_source,
        extrinsic_source=motion.extrinsic_source,
        level_source=motion.level_source,
        measurement_mode=settings.measurement_mode,
        seconds=prepared.prepare_s + time.perf_counter() - t0,
    )


def evaluate_sequence(
    reader: SequenceReader,
    frames: Sequence[int],
    localizer: MapLocalizer,
    motion: MotionInput,
    strategies: Sequence[StrategyCovariances],
    settings: KalmanConfig = KalmanConfig(),
) -> SequenceEvaluation:
    """ICP only and one filter per strategy over consecutive frames of one sequence.

    Parameters
    ----------
    reader : the sequence (ground truth for the initial state, the maps and the metrics).
    frames : (F,) ascending evaluated frames, F >= 3.
    localizer : ICP against the prior local maps.
    motion : IMU records over these frames (neucov.evaluation.motion.motion_input).
    strategies : covariances per strategy, each (M, 6, 6) for the M frames with a map, in order
        (neucov.evaluation.strategies.build_strategies with localizer.frames_with_map(frames)).
    settings : the kalman section: filter settings (the IMU noise model, the initial
        covariance, the significance level) and the measurement mode.

    Raises
    ------
    DataError : no ground truth for a frame, IMU records of other frames, too few frames.
    """
    prepared = prepare_sequence(reader, frames, localizer, motion, strategies, settings)
    return filter_sequence(prepared, settings)
