"""Calibration of a covariance model on validation drives: one scale on its covariances so that
its NEES on ICP's errors there has the chi-square expectation.

The filter uses a predicted covariance Y_hat as the law of ICP's error e against the filter's own
map (draw 0, neucov.draws). A model trained on KL can be right in shape and wrong in
size; an overconfident one (NEES above 6) makes the filter trust ICP too much. One factor s on
the whole 6x6 (translation and rotation together, so correlations stay as predicted):

    NEES_k(s) = e_k^T (s Y_hat_k)^-1 e_k = NEES_k(1) / s,
    s = mean_k NEES_k(1) / 6

gives a mean NEES of exactly 6 on the validation errors: a closed form, no search. Each scan
counts once: its NEES is the mean over its errors (the trials of draw 0, which all start from
the deployment regime's law), then the mean is over scans. The filter's floor is not part of it
(a kalman setting, applied after).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from neucov.errors import DataError

DOF = 6


@dataclass(frozen=True)
class Calibration:
    """scale : s, the factor on the model's covariances (1 when uncalibrated).
    mean_nees_before : the validation mean NEES at s = 1 (NaN when not calibrated).
    n_scans, n_errors : validation scans and ICP errors it was fitted on.
    block : which entries s scales ("all": the whole 6x6).
    source : what the errors were (or why there is no calibration)."""

    scale: float = 1.0
    mean_nees_before: float = float("nan")
    n_scans: int = 0
    n_errors: int = 0
    block: str = "all"
    source: str = "not calibrated"

    def as_dict(self) -> dict:
        return asdict(self)


def scan_nees(Y_hat: np.ndarray, errors: Sequence[np.ndarray]) -> np.ndarray:
    """(B,) each scan's mean NEES e^T Y_hat^-1 e over its errors ((n_b, 6) each, [u; omega]);
    NaN for a scan without errors."""
    Y_hat = np.asarray(Y_hat, dtype=np.float64)
    if Y_hat.ndim != 3 or Y_hat.shape[1:] != (DOF, DOF) or len(Y_hat) != len(errors):
        raise DataError(
            f"calibration: expected ({len(errors)}, 6, 6) covariances, got {Y_hat.shape}"
        )
    out = np.full(len(Y_hat), np.nan)
    for k, (Y, e) in enumerate(zip(Y_hat, errors, strict=True)):
        e = np.asarray(e, dtype=np.float64).reshape(-1, DOF)
        if len(e):
            L = np.linalg.cholesky(0.5 * (Y + Y.T))
            z = np.linalg.solve(L, e.T)
            out[k] = float(np.mean(np.sum(z * z, axis=0)))
    return out


def fit_calibration(
    Y_hat: np.ndarray, errors: Sequence[np.ndarray], source: str = "validation ICP errors"
) -> Calibration:
    """The scale s with mean NEES exactly 6 over the scans that have errors (module docstring).

    Raises DataError when no scan has an error or a covariance is not positive definite."""
    try:
        nees = scan_nees(Y_hat, errors)
    except np.linalg.LinAlgError as exc:
        raise DataError(
            f"calibration: a predicted covariance is not positive definite ({exc})"
        ) from None
    has = np.isfinite(nees)
    if not has.any():
        raise DataError("calibration: no validation scan has an ICP error to calibrate on")
    before = float(nees[has].mean())
    n_errors = int(sum(len(np.asarray(e).reshape(-1, DOF)) for e in errors))
    return Calibration(before / DOF, before, int(has.sum()), n_errors, "all", source)
