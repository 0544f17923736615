"""Measurement covariances for the filter, one (F, 6, 6) array per strategy.

Every strategy gives covariances in the twist order [u; omega], as a right perturbation in the
scan frame, T_meas = T_true Exp(n), n ~ N(0, Sigma): the covariances table's convention.

    fixed      the mean of the sequence's Monte Carlo covariances (the table's ``cov``, the
               paper's uncentred Y) over all its rows for the config hash: one matrix for every
               frame, the paper's "fixed covariance"
    fixed_predicted  the mean of the predictor's covariances over the measured frames: the
               fixed covariance as the paper's last sentence reads it (needs no Monte Carlo
               covariance of the test sequence)
    predicted  a CovariancePredictor (`neucov.learning.SequencePredictor` over a logged model,
               or any object with ``predict(sequence, frames)``); a hybrid predictor (its
               ``closed_form_input`` set) predicts online instead, from each scan and the
               closed form at the ICP result the filter just got (``predict_at``)
    oracle     each frame's own Monte Carlo covariance from the table
    hessian    the table's closed-form ``cov_hessian`` of each frame (at ground truth: a reference)
    censi      the table's closed-form ``cov_censi`` of each frame (at ground truth: a reference)
    hessian_icp, censi_icp  the same closed forms at each ICP result, as a deployed system has
               them (the scan, its map and the pose ICP returned; computed while the filter runs,
               neucov.evaluation.localizer.MapLocalizer.closed_form)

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
from neucov.kalman.kalman_config import Strategy
from neucov.store import CovarianceStore

STRATEGIES: tuple[str, ...] = get_args(Strategy)
_TABLE_COLUMNS = {"oracle": "cov", "hessian": "cov_hessian", "censi": "cov_censi"}
#: Strategies computed at each ICP result while the filter runs: name -> closed-form method.
AT_ICP_RESULT = {"hessian_icp": "hessian", "censi_icp": "censi"}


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
    """The covariances table's rows of one sequence: frame -> (6, 6) for each column."""

    frames: np.ndarray
    cov: np.ndarray
    cov_hessian: np.ndarray
    cov_censi: np.ndarray
    regimes: tuple[str | None, ...] = ()


def load_table_covariances(
    store: CovarianceStore, sequence: str, config_hash: str, engine: str
) -> TableCovariances:
    """One sequence's rows of ``config_hash`` and ``engine`` from the covariance store."""
    rows = store.rows(config_hash, engine, sequence=sequence)

    def stack(values) -> np.ndarray:
        return np.array(list(values), dtype=float).reshape(-1, 6, 6)

    return TableCovariances(
        np.array([r.frame for r in rows], dtype=int),
        stack(r.Y for r in rows),
        stack(r.Y_hessian for r in rows),
        stack(r.Y_censi for r in rows),
        tuple(r.regime for r in rows),
    )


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
    """A covariance strategy from the table: "fixed", "oracle", "hessian" or "censi".

    floor : (6,) variances added to every covariance (module docstring), or None.
    """
    if len(table.frames) == 0:
        return StrategyCovariances(
            name, None, f"no rows for sequence {sequence} in the covariances table"
        )
    if name == "fixed":
        mean = table.cov.mean(axis=0)
        C = np.broadcast_to(mean, (len(frames), 6, 6)).copy()
        return StrategyCovariances(
            name, check_positive_definite(name, sequence, frames, _floored(C, floor))
        )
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
    C = column[[index[int(f)] for f in frames]]
    return StrategyCovariances(
        name, check_positive_definite(name, sequence, frames, _floored(C, floor))
    )


def predicted_strategy(
    predictor: CovariancePredictor | None,
    sequence: str,
    frames: Sequence[int],
    floor: np.ndarray | None = None,
) -> StrategyCovariances:
    """The "predicted" strategy: the predictor's covariances plus the floor, checked.

    Raises
    ------
    NeucovError : the predictor raised (the message names it, the sequence and the cause).
    DataError : its output has the wrong shape or is not positive definite.
    """
    raw = raw_predictions(predictor, sequence, frames)
    if raw.covariances is None:
        return raw
    return StrategyCovariances(
        "predicted",
        check_positive_definite("predicted", sequence, frames, _floored(raw.covariances, floor)),
    )


def raw_predictions(
    predictor: CovariancePredictor | None, sequence: str, frames: Sequence[int]
) -> StrategyCovariances:
    """The predictor's covariances as they come (no floor, not checked), or why there are none.

    Raises
    ------
    NeucovError : the predictor raised (the message names it, the sequence and the cause).
    """
    if predictor is None:
        return StrategyCovariances("predicted", None, "no covariance predictor (model) given")
    try:
        C = predictor.predict(sequence, list(frames))
    except Exception as exc:
        raise NeucovError(
            f"strategy 'predicted', sequence {sequence}: predictor {type(predictor).__name__} "
            f"failed on {len(frames)} frames: {type(exc).__name__}: {exc}"
        ) from exc
    return StrategyCovariances("predicted", np.asarray(C, dtype=float))


def scale_strategy(
    strategy: StrategyCovariances,
    scale: float,
    sequence: str,
    frames: Sequence[int],
    floor: np.ndarray | None = None,
) -> StrategyCovariances:
    """The strategy with its covariances times ``scale`` before the floor (kalman
    ``covariance_scale``): C' = scale (C - floor) + floor for covariances given up front, the
    online ones scaled as they are computed. A skipped strategy stays as it is."""
    if scale == 1.0 or strategy.skipped is not None:
        return strategy
    if not scale > 0:
        raise NeucovError(f"strategy {strategy.name!r}: covariance scale must be > 0, got {scale}")
    if strategy.covariances is None:
        return replace(strategy, scale=scale)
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
) -> list[StrategyCovariances]:
    """Covariances of each named strategy for the measured frames, in the given order.

    floor : (6,) variances added to every strategy's covariances (module docstring), or None.
    """
    unknown = [n for n in names if n not in STRATEGIES]
    if unknown:
        raise NeucovError(f"unknown covariance strategies {unknown}; known: {list(STRATEGIES)}")
    out = []
    predicted = None
    hybrid = getattr(predictor, "closed_form_input", None)
    # A map-aware model predicts online too: against the filter's prior map at each ICP result.
    map_aware = bool(getattr(predictor, "map_features", False))
    hybrid = hybrid or ("hessian" if map_aware else None)
    if ("predicted" in names or "fixed_predicted" in names) and hybrid is None:
        predicted = raw_predictions(predictor, sequence, frames)
    for name in names:
        if name == "predicted" and map_aware:
            out.append(
                StrategyCovariances(
                    name,
                    None,
                    at_icp_result=hybrid,
                    floor=floor,
                    correction=lambda frame, C, m: predictor.predict_at(sequence, frame, C, m),
                    map_aware=True,
                )
            )
            continue
        if name == "predicted" and hybrid is not None:
            out.append(
                StrategyCovariances(
                    name,
                    None,
                    at_icp_result=hybrid,
                    floor=floor,
                    correction=lambda frame, C: predictor.predict_at(sequence, frame, C),
                )
            )
        elif name == "fixed_predicted" and hybrid is not None:
            out.append(
                StrategyCovariances(
                    name, None, "a hybrid model predicts at each ICP result, not per sequence"
                )
            )
        elif name == "predicted":
            C = predicted.covariances
            out.append(
                StrategyCovariances("predicted", None, predicted.skipped)
                if C is None
                else StrategyCovariances(
                    "predicted", check_positive_definite(name, sequence, frames, _floored(C, floor))
                )
            )
        elif name == "fixed_predicted":
            C = predicted.covariances
            if C is None:
                out.append(StrategyCovariances(name, None, predicted.skipped))
                continue
            mean = np.broadcast_to(C.mean(axis=0), C.shape).copy()
            out.append(
                StrategyCovariances(
                    name, check_positive_definite(name, sequence, frames, _floored(mean, floor))
                )
            )
        elif name in AT_ICP_RESULT:
            out.append(StrategyCovariances(name, None, at_icp_result=AT_ICP_RESULT[name],
                                           floor=floor))  # fmt: skip
        elif table is None:
            out.append(StrategyCovariances(name, None, "no covariances table given"))
        else:
            out.append(table_strategy(name, table, sequence, frames, floor))
    return out
