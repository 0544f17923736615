"""Measurement covariances for the filter, one (F, 6, 6) array per strategy.

Every strategy gives covariances in the twist order [u; omega], as a right perturbation in the
scan frame, T_meas = T_true Exp(n), n ~ N(0, Sigma): the covariances table's convention.

    fixed      the mean of the TRAINING split's Monte Carlo covariances (the table's ``cov``,
               the paper's uncentred Y) for the config hash and engine: one matrix for every
               frame, the paper's "fixed covariance" as a deployed system can have it (it reads
               no row of the evaluated sequence)
    fixed_test_mean  the mean of the evaluated sequence's own Monte Carlo covariances: the
               fixed covariance read as the paper's sequence mean; a reference, not deployable
    fixed_predicted  the mean of the predictor's covariances over the measured frames
    predicted  a CovariancePredictor (`neucov.learning.SequencePredictor` over a logged model,
               or any object with ``predict(sequence, frames)``), times the model's calibration
               scale (its ``calibration_scale``, fitted on validation drives; 1 when it has
               none); a hybrid predictor (its ``closed_form_input`` set) predicts online
               instead, from each scan and the closed form at the ICP result the filter just got
               (``predict_at``)
    predicted_uncalibrated  the same without the calibration scale
    untrained  the learned model's starting point (the predictor's ``untrained``: for a hybrid
               the initial blend of the calibrated closed form and the training mean, for a
               model trained from scratch its initialisation), evaluated as "predicted" is
    oracle_own_map  each frame's own Monte Carlo covariance from the table, over all map draws:
               it includes draw 0, the map the filter localizes against, so it partly knows the
               measurement's own error (neucov.draws)
    oracle_other_draws  each frame's uncentred Monte Carlo covariance over the trials whose map
               draw is not the filter's (the trials table): the honest ceiling
    hessian    the table's closed-form ``cov_hessian`` of each frame (at ground truth: a reference)
    censi      the table's closed-form ``cov_censi`` of each frame (at ground truth: a reference)
    hessian_icp, censi_icp  the same closed forms at each ICP result, as a deployed system has
               them (the scan, its map and the pose ICP returned; computed while the filter runs,
               neucov.evaluation.localizer.MapLocalizer.closed_form)
    regrid_icp the grid-specific part of each ICP result's error, d d^T + S / n from ICP on n
               shifted voxel grids of the same map (neucov.generation.regrid, computed while the
               filter runs),
               plus ``regrid_residual`` times the fixed covariance (the training mean) for the
               part no scan shows; skipped without training rows

Per-frame strategies need a row for every measured frame: when some are missing the strategy is
skipped and the reason lists them (a partial oracle would not be comparable with the others). A
strategy skipped for lack of data is reported, never silently dropped.

Floor. Monte Carlo covariances are numerically singular: trials that converge land on the same
minimum to within ICP's tolerance, so most eigenvalues are 1e-20..1e-12 (measured on the
simulator: 5 of 6 below 1e-8 on a street frame) and a few are ~1e-3 from the trials that end
elsewhere. They describe where ICP ends from a wrong start, not the sensor noise that moves the
minimum itself. Every strategy therefore gets the same diagonal floor added,
Sigma = C + diag(floor), the variance of ICP's error at its minimum (a setting; 0 disables it).
A covariance that is still not positive definite after symmetrisation and the floor is a
DataError naming the strategy, sequence and frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Protocol, get_args, runtime_checkable

import numpy as np

from neucov.errors import DataError, NeucovError
from neucov.kalman.kalman_config import RENAMED_STRATEGIES, Strategy
from neucov.store import CovarianceStore

STRATEGIES: tuple[str, ...] = get_args(Strategy)
_TABLE_COLUMNS = {
    "oracle_own_map": "cov",
    "oracle_other_draws": "cov_other_draws",
    "hessian": "cov_hessian",
    "censi": "cov_censi",
}
#: Strategies computed at each ICP result while the filter runs: name -> closed-form method.
AT_ICP_RESULT = {"hessian_icp": "hessian", "censi_icp": "censi", "regrid_icp": "regrid"}
#: Strategies the learned model gives: name -> (which model, calibrated).
MODEL_STRATEGIES = {
    "predicted": ("trained", True),
    "predicted_uncalibrated": ("trained", False),
    "untrained": ("untrained", True),
}
#: The strategies that need the covariance model.
NEEDS_MODEL = frozenset({*MODEL_STRATEGIES, "fixed_predicted"})
#: The prefix of the floor-sensitivity rows: the own-map oracle with the floor times a factor.
FLOOR_ROW_PREFIX = "oracle_own_map_floor_x"
#: A reader's label of each strategy (a table may use its own).
LABELS = {
    "icp_only": "ICP only",
    "fixed": "Fixed covariance (training mean)",
    "fixed_test_mean": "Fixed covariance (test drive's own mean, not deployable)",
    "fixed_predicted": "Fixed covariance (mean of the predicted)",
    "predicted": "Predicted covariance (calibrated)",
    "predicted_uncalibrated": "Predicted covariance (uncalibrated)",
    "untrained": "Learned model's starting point (untrained)",
    "oracle_own_map": "Oracle, knows the filter's own map error",
    "oracle_other_draws": "Oracle from the other map draws (honest ceiling)",
    "hessian": "Hessian at ground truth (reference)",
    "censi": "Censi at ground truth (reference)",
    "hessian_icp": "Hessian at the ICP result",
    "censi_icp": "Censi at the ICP result",
    "regrid_icp": "Shifted voxel grids at the ICP result, plus part of fixed",
}


#: Names in tables written before a rename -> today's (``oracle`` knew the filter's own map).
RENAMED = {**RENAMED_STRATEGIES, "oracle_floor_x": FLOOR_ROW_PREFIX}


def canonical(strategy: str) -> str:
    """Today's name of a strategy, also for rows written under an older name."""
    for old, new in RENAMED.items():
        if strategy == old or (old.endswith("_x") and strategy.startswith(old)):
            return new + strategy[len(old) :]
    return strategy


def strategy_label(strategy: str) -> str:
    """The label of a strategy (floor-sensitivity rows: ``oracle_own_map_floor_x<f>``)."""
    if strategy.startswith(FLOOR_ROW_PREFIX):
        return f"{LABELS['oracle_own_map']}, floor x{strategy[len(FLOOR_ROW_PREFIX) :]}"
    return LABELS.get(strategy, strategy)


@runtime_checkable
class CovariancePredictor(Protocol):
    """Anything that predicts the ICP covariance of scans: (F, 6, 6), [u; omega], scan frame."""

    def predict(self, sequence: str, frames: Sequence[int]) -> np.ndarray: ...


@dataclass(frozen=True)
class StrategyCovariances:
    """The measurement covariances of one strategy, or why it was skipped.

    name : strategy name.
    covariances : (F, 6, 6) one per measured frame, or None when skipped or computed online.
    skipped : the reason, or None.
    at_icp_result : the closed-form method ("hessian", "censi") when the covariances are computed
        at each ICP result as the filter runs (neucov.evaluation.sequence), else None.
    floor : (6,) variances the online covariances get added, as every other strategy's.
    correction : for a hybrid model, (frame, closed form) -> its covariance of the frame: the
        online closed form goes through it before the floor.
    scale : factor on the online covariances before the floor (a model's calibration times the
        kalman ``covariance_scale``).
    """

    name: str
    covariances: np.ndarray | None
    skipped: str | None = None
    at_icp_result: str | None = None
    floor: np.ndarray | None = None
    correction: Callable[[int, np.ndarray], np.ndarray] | None = None
    scale: float = 1.0
    #: The correction is a map-aware model's: (frame, closed form, map input) -> covariance,
    #: the map input the filter's prior map at its ICP result (MapLocalizer.map_input).
    map_aware: bool = False


@dataclass(frozen=True)
class TableCovariances:
    """The covariances table's rows of one sequence: frame -> (6, 6) for each column, and what
    the table-based strategies need beside them.

    train_mean : (6, 6) mean ``cov`` of the training split's rows (same config hash and engine),
        or None when there are none (``fixed`` is then skipped with ``train_skipped``).
    cov_other_draws : (F, 6, 6) each frame's covariance over the trials not on the filter's map
        (neucov.draws), NaN where a frame has too few; None with ``other_skipped``.
    """

    frames: np.ndarray
    cov: np.ndarray
    cov_hessian: np.ndarray
    cov_censi: np.ndarray
    regimes: tuple[str | None, ...] = ()
    train_mean: np.ndarray | None = None
    n_train: int = 0
    train_skipped: str | None = "the training split's rows were not read"
    cov_other_draws: np.ndarray | None = None
    other_skipped: str | None = "the trials were not read (map_draws not given)"


def load_table_covariances(
    store: CovarianceStore,
    sequence: str,
    config_hash: str,
    engine: str,
    map_draws: int | None = None,
) -> TableCovariances:
    """One sequence's rows of ``config_hash`` and ``engine`` from the covariance store, the
    training split's mean covariance, and (with ``map_draws``, the configuration's
    ``local_map.map_draws``) each frame's covariance over the trials of the other map draws."""
    rows = store.rows(config_hash, engine, sequence=sequence)

    def stack(values) -> np.ndarray:
        return np.array(list(values), dtype=float).reshape(-1, 6, 6)

    frames = np.array([r.frame for r in rows], dtype=int)
    train = store.rows(config_hash, engine, split="train")
    train_mean, train_skipped = None, None
    if train:
        train_mean = stack(r.Y for r in train).mean(axis=0)
    else:
        train_skipped = f"no training-split rows for config hash {config_hash} and engine {engine}"
    other, other_skipped = _other_draws(store, sequence, config_hash, engine, frames, map_draws)
    return TableCovariances(
        frames,
        stack(r.Y for r in rows),
        stack(r.Y_hessian for r in rows),
        stack(r.Y_censi for r in rows),
        tuple(r.regime for r in rows),
        train_mean,
        len(train),
        train_skipped,
        other,
        other_skipped,
    )


def _other_draws(
    store: CovarianceStore,
    sequence: str,
    config_hash: str,
    engine: str,
    frames: np.ndarray,
    map_draws: int | None,
) -> tuple[np.ndarray | None, str | None]:
    from neucov.draws import FILTER_DRAW, draw_covariances, load_trial_errors

    if map_draws is None:
        return None, "the trials were not read (map_draws not given)"
    if map_draws < 2:
        return None, (
            "one map draw: every trial ran on the filter's own map, so there are no other draws"
        )
    if "trials" not in store.tables:
        return None, "the covariance store names no trials table"
    errors = load_trial_errors(store, config_hash, engine, [sequence])
    if not len(errors):
        return None, (
            f"no trial rows for sequence {sequence} (config hash {config_hash}, engine "
            f"{engine}; generation.store_trials off?)"
        )
    C, _ = draw_covariances(frames, errors, map_draws, exclude=(FILTER_DRAW,))
    return C, None


def check_positive_definite(
    name: str, sequence: str, frames: Sequence[int], C: np.ndarray
) -> np.ndarray:
    """Symmetrise (F, 6, 6) covariances and check them; returns the symmetrised array.

    Raises
    ------
    DataError : wrong shape, not finite, or not positive definite (names strategy, sequence and
        the first offending frame, with its eigenvalues).
    """
    C = np.asarray(C, dtype=float)
    if C.shape != (len(frames), 6, 6):
        raise DataError(
            f"strategy {name!r}, sequence {sequence}: expected covariances "
            f"({len(frames)}, 6, 6), got {C.shape}"
        )
    C = 0.5 * (C + np.swapaxes(C, 1, 2))
    finite = np.isfinite(C).all(axis=(1, 2))
    eig = np.where(finite[:, None], np.linalg.eigvalsh(np.where(finite[:, None, None], C, 0)), -1)
    bad = ~(finite & (eig > 0).all(axis=1))
    if bad.any():
        k = int(np.argmax(bad))
        what = (
            "not finite"
            if not finite[k]
            else f"not positive definite (eigenvalues {eig[k].tolist()})"
        )
        raise DataError(
            f"strategy {name!r}, sequence {sequence}: measurement covariance is {what}",
            frame=int(frames[k]),
        )
    return C


def at_icp_result(
    strategy: StrategyCovariances, closed_form, sequence: str, measurement, map_input=None
) -> np.ndarray:
    """The online strategy's covariance of one ICP measurement: the closed form at its result
    (through a hybrid model's correction, when the strategy has one) plus the strategy's floor,
    checked (``closed_form(measurement, method)`` computes it; ``map_input(measurement)`` the
    prior map and ICP result a map-aware model takes)."""
    C = closed_form(measurement, strategy.at_icp_result)
    if strategy.correction is not None:
        try:
            if strategy.map_aware:
                C = strategy.correction(measurement.frame, C, map_input(measurement))
            else:
                C = strategy.correction(measurement.frame, C)
        except Exception as exc:
            raise NeucovError(
                f"strategy {strategy.name!r}, sequence {sequence}, frame {measurement.frame}: "
                f"the hybrid model failed: {type(exc).__name__}: {exc}"
            ) from exc
    C = strategy.scale * np.asarray(C, dtype=float)[None]
    return check_positive_definite(
        strategy.name, sequence, [measurement.frame], _floored(C, strategy.floor)
    )[0]


def _floored(C: np.ndarray, floor: np.ndarray | None) -> np.ndarray:
    return C if floor is None else C + np.diag(np.asarray(floor, dtype=float))


def table_strategy(
    name: str,
    table: TableCovariances,
    sequence: str,
    frames: Sequence[int],
    floor: np.ndarray | None = None,
) -> StrategyCovariances:
    """A covariance strategy from the table: "fixed", "fixed_test_mean", "oracle_own_map",
    "oracle_other_draws", "hessian" or "censi".

    floor : (6,) variances added to every covariance (module docstring), or None.
    """
    if name == "fixed":
        if table.train_mean is None:
            return StrategyCovariances(name, None, table.train_skipped)
        C = np.broadcast_to(table.train_mean, (len(frames), 6, 6)).copy()
        return StrategyCovariances(
            name, check_positive_definite(name, sequence, frames, _floored(C, floor))
        )
    if len(table.frames) == 0:
        return StrategyCovariances(
            name, None, f"no rows for sequence {sequence} in the covariances table"
        )
    if name == "fixed_test_mean":
        mean = table.cov.mean(axis=0)
        C = np.broadcast_to(mean, (len(frames), 6, 6)).copy()
        return StrategyCovariances(
            name, check_positive_definite(name, sequence, frames, _floored(C, floor))
        )
    if name == "oracle_other_draws" and table.cov_other_draws is None:
        return StrategyCovariances(name, None, table.other_skipped)
    column = getattr(table, _TABLE_COLUMNS[name])
    index = {int(f): i for i, f in enumerate(table.frames)}
    missing = [int(f) for f in frames if int(f) not in index]
    if missing:
        return StrategyCovariances(
            name,
            None,
            f"{len(missing)} of {len(frames)} measured frames have no covariance row "
            f"(first {missing[:5]})",
        )
    if name == "oracle_other_draws":
        short = [int(f) for f in frames if not np.isfinite(column[index[int(f)]]).all()]
        if short:
            return StrategyCovariances(
                name,
                None,
                f"{len(short)} of {len(frames)} measured frames have fewer than two trials off "
                f"the filter's map (first {short[:5]})",
            )
    C = column[[index[int(f)] for f in frames]]
    return StrategyCovariances(
        name, check_positive_definite(name, sequence, frames, _floored(C, floor))
    )


def predicted_strategy(
    predictor: CovariancePredictor | None,
    sequence: str,
    frames: Sequence[int],
    floor: np.ndarray | None = None,
    name: str = "predicted",
    cache: dict[int, StrategyCovariances] | None = None,
) -> StrategyCovariances:
    """A model strategy (``name`` in MODEL_STRATEGIES: "predicted", "predicted_uncalibrated",
    "untrained"): the model's covariances, times its calibration scale where the strategy is
    calibrated, plus the floor, checked. A hybrid model's covariances are computed online, at
    each ICP result. ``cache`` (id(model) -> its raw predictions) spares a second inference
    when several strategies use one model.

    Raises
    ------
    NeucovError : the predictor raised (the message names it, the sequence and the cause).
    DataError : its output has the wrong shape or is not positive definite.
    """
    model, calibrated = _model_of(name, predictor)
    if model is None:
        return StrategyCovariances(name, None, calibrated)
    scale = calibration_scale(model) if calibrated is True else 1.0
    hybrid = getattr(model, "closed_form_input", None)
    if getattr(model, "map_features", False):
        # A map-aware model predicts online too: against the filter's prior map at each ICP
        # result (its closed form is the Hessian there, for a hybrid or not).
        return StrategyCovariances(
            name,
            None,
            at_icp_result=hybrid or "hessian",
            floor=floor,
            correction=lambda frame, C, m: model.predict_at(sequence, frame, C, m),
            scale=scale,
            map_aware=True,
        )
    if hybrid is not None:
        return StrategyCovariances(
            name,
            None,
            at_icp_result=hybrid,
            floor=floor,
            correction=lambda frame, C: model.predict_at(sequence, frame, C),
            scale=scale,
        )
    raw = _cached_raw(model, sequence, frames, name, cache)
    if raw.covariances is None:
        return replace(raw, name=name)
    return StrategyCovariances(
        name,
        check_positive_definite(name, sequence, frames, _floored(scale * raw.covariances, floor)),
    )


def _cached_raw(model, sequence, frames, name, cache) -> StrategyCovariances:
    if cache is None:
        return raw_predictions(model, sequence, frames, name)
    if id(model) not in cache:
        cache[id(model)] = raw_predictions(model, sequence, frames, name)
    return cache[id(model)]


def calibration_scale(predictor) -> float:
    """A model's calibration scale (its ``calibration_scale``; 1 when it has none)."""
    scale = getattr(predictor, "calibration_scale", None)
    scale = 1.0 if scale is None else float(scale)
    if not (np.isfinite(scale) and scale > 0):
        raise NeucovError(f"model {predictor!r}: calibration scale must be > 0, got {scale}")
    return scale


def _model_of(name: str, predictor) -> tuple[object | None, bool | str]:
    """(the model a model strategy evaluates, whether calibrated), or (None, why skipped)."""
    which, calibrated = MODEL_STRATEGIES[name]
    if predictor is None:
        return None, "no covariance predictor (model) given"
    if which == "untrained":
        initial = getattr(predictor, "untrained", None)
        if initial is None:
            return None, "the model carries no initial weights (logged before they were stored)"
        return initial, calibrated
    return predictor, calibrated


def raw_predictions(
    predictor: CovariancePredictor | None,
    sequence: str,
    frames: Sequence[int],
    name: str = "predicted",
) -> StrategyCovariances:
    """The predictor's covariances as they come (no floor, not checked), or why there are none.

    Raises
    ------
    NeucovError : the predictor raised (the message names it, the sequence and the cause).
    """
    if predictor is None:
        return StrategyCovariances(name, None, "no covariance predictor (model) given")
    try:
        C = predictor.predict(sequence, list(frames))
    except Exception as exc:
        raise NeucovError(
            f"strategy {name!r}, sequence {sequence}: predictor {type(predictor).__name__} "
            f"failed on {len(frames)} frames: {type(exc).__name__}: {exc}"
        ) from exc
    return StrategyCovariances(name, np.asarray(C, dtype=float))


def scale_strategy(
    strategy: StrategyCovariances,
    scale: float,
    sequence: str,
    frames: Sequence[int],
    floor: np.ndarray | None = None,
) -> StrategyCovariances:
    """The strategy with its covariances times ``scale`` before the floor (kalman
    ``covariance_scale``): C' = scale (C - floor) + floor for covariances given up front, the
    online ones scaled as they are computed (on top of a model's calibration). A skipped
    strategy stays as it is."""
    if scale == 1.0 or strategy.skipped is not None:
        return strategy
    if not scale > 0:
        raise NeucovError(f"strategy {strategy.name!r}: covariance scale must be > 0, got {scale}")
    if strategy.covariances is None:
        return replace(strategy, scale=strategy.scale * scale)
    F = 0.0 if floor is None else np.diag(np.asarray(floor, dtype=float))
    C = scale * (strategy.covariances - F) + F
    return replace(
        strategy, covariances=check_positive_definite(strategy.name, sequence, frames, C)
    )


def build_strategies(
    names: Sequence[str],
    sequence: str,
    frames: Sequence[int],
    table: TableCovariances | None,
    predictor: CovariancePredictor | None,
    floor: np.ndarray | None = None,
    regrid_residual: float | None = 0.25,
) -> list[StrategyCovariances]:
    """Covariances of each named strategy for the measured frames, in the given order.

    floor : (6,) variances added to every strategy's covariances (module docstring), or None.
    regrid_residual : the share of the fixed covariance ``regrid_icp`` adds (kalman section);
        None: the localizer has no grid shifts (local_map.grid_shifts 0), regrid_icp is skipped.
    """
    unknown = [n for n in names if n not in STRATEGIES]
    if unknown:
        raise NeucovError(f"unknown covariance strategies {unknown}; known: {list(STRATEGIES)}")
    out = []
    cache: dict[int, StrategyCovariances] = {}
    for name in names:
        if name in MODEL_STRATEGIES:
            out.append(predicted_strategy(predictor, sequence, frames, floor, name, cache))
        elif name == "fixed_predicted":
            out.append(_fixed_predicted(predictor, sequence, frames, floor, cache))
        elif name == "regrid_icp":
            out.append(_regrid_strategy(table, floor, regrid_residual))
        elif name in AT_ICP_RESULT:
            out.append(StrategyCovariances(name, None, at_icp_result=AT_ICP_RESULT[name],
                                           floor=floor))  # fmt: skip
        elif table is None:
            out.append(StrategyCovariances(name, None, "no covariances table given"))
        else:
            out.append(table_strategy(name, table, sequence, frames, floor))
    return out


def _regrid_strategy(
    table: TableCovariances | None, floor: np.ndarray | None, residual: float | None
) -> StrategyCovariances:
    name = "regrid_icp"
    if residual is None:
        return StrategyCovariances(name, None, "local_map.grid_shifts is 0: no shifted grids")
    if table is None:
        return StrategyCovariances(name, None, "no covariances table given")
    if table.train_mean is None:
        return StrategyCovariances(name, None, table.train_skipped)
    part = residual * table.train_mean
    return StrategyCovariances(
        name, None, at_icp_result="regrid", floor=floor, correction=lambda frame, C: C + part
    )


def _fixed_predicted(
    predictor, sequence: str, frames: Sequence[int], floor: np.ndarray | None, cache=None
) -> StrategyCovariances:
    """The mean of the (calibrated) predicted covariances over the measured frames."""
    name = "fixed_predicted"
    if predictor is not None and getattr(predictor, "closed_form_input", None) is not None:
        return StrategyCovariances(
            name, None, "a hybrid model predicts at each ICP result, not per sequence"
        )
    raw = _cached_raw(predictor, sequence, frames, name, cache)
    if raw.covariances is None:
        return replace(raw, name=name)
    C = calibration_scale(predictor) * raw.covariances
    mean = np.broadcast_to(C.mean(axis=0), C.shape).copy()
    return StrategyCovariances(
        name, check_positive_definite(name, sequence, frames, _floored(mean, floor))
    )
