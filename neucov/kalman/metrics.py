"""Trajectory accuracy (ADE, FDE) and filter consistency (NEES with chi-square bounds).

Pose errors follow the covariance dataset's convention: xi = log(T_gt^-1 @ T_est) in se(3), twist
order [u; omega] (translation first), a right perturbation in the body frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from neucov.errors import NeucovError
from neucov.kalman.kalman_config import KalmanConfig
from neucov.lie import se3_inv, se3_log


def _check_positions(p_est: np.ndarray, p_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p_est = np.asarray(p_est, dtype=float)
    p_gt = np.asarray(p_gt, dtype=float)
    if p_est.ndim != 2 or p_est.shape[1] != 3 or p_est.shape != p_gt.shape or len(p_est) == 0:
        raise ValueError(
            f"expected two (F, 3) position arrays with F > 0, got {p_est.shape} and {p_gt.shape}"
        )
    return p_est, p_gt


def ade(p_est: np.ndarray, p_gt: np.ndarray) -> float:
    """Average displacement error: the mean Euclidean distance between estimated and true positions.

    Parameters
    ----------
    p_est, p_gt : (F, 3) positions in metres, same frame (world).

    Returns
    -------
    float, metres.
    """
    p_est, p_gt = _check_positions(p_est, p_gt)
    return float(np.mean(np.linalg.norm(p_est - p_gt, axis=1)))


def fde(p_est: np.ndarray, p_gt: np.ndarray) -> float:
    """Final displacement error: the Euclidean distance at the last frame.

    Parameters
    ----------
    p_est, p_gt : (F, 3) positions in metres, same frame (world).

    Returns
    -------
    float, metres.
    """
    p_est, p_gt = _check_positions(p_est, p_gt)
    return float(np.linalg.norm(p_est[-1] - p_gt[-1]))


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """Pose error log(T_gt^-1 @ T_est) in the twist order [u; omega].

    Parameters
    ----------
    T_est, T_gt : (..., 4, 4) T_world_body poses.

    Returns
    -------
    (..., 6) error twists: translation (metres, body frame of T_gt), then rotation (radians).
    """
    T_est = np.asarray(T_est, dtype=float)
    T_gt = np.asarray(T_gt, dtype=float)
    if T_est.shape != T_gt.shape or T_est.shape[-2:] != (4, 4):
        raise ValueError(
            f"pose_error: expected two (..., 4, 4) arrays, got {T_est.shape}, {T_gt.shape}"
        )
    return se3_log(se3_inv(T_gt) @ T_est)


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared e_k^T P_k^-1 e_k of every step.

    Parameters
    ----------
    errors : (F, d) estimation errors.
    covariances : (F, d, d) the covariances the estimator claims for them.

    Returns
    -------
    (F,) NEES values; chi-square with d degrees of freedom for a consistent estimator.
    """
    e = np.asarray(errors, dtype=float)
    P = np.asarray(covariances, dtype=float)
    if e.ndim != 2 or P.shape != (*e.shape, e.shape[1]):
        raise ValueError(
            f"nees: expected errors (F, d) and covariances (F, d, d), got {e.shape}, {P.shape}"
        )
    # Cholesky solves rather than inverses: the covariances can be very ill-conditioned.
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        for k, Pk in enumerate(P):
            if not np.all(np.linalg.eigvalsh(0.5 * (Pk + Pk.T)) > 0):
                raise NeucovError(
                    f"nees: covariance of step {k} is not positive definite "
                    f"(eigenvalues {np.linalg.eigvalsh(0.5 * (Pk + Pk.T)).tolist()})"
                ) from None
        raise
    w = np.linalg.solve(L, e[..., None])[..., 0]
    return np.einsum("fi,fi->f", w, w)


@dataclass(frozen=True)
class NeesSummary:
    """Chi-square consistency test of a sequence of NEES values.

    mean_nees : average NEES over the F steps (d for a consistent estimator).
    lower, upper : two-sided bounds on the average: chi2.ppf((alpha/2, 1 - alpha/2), F d) / F.
    step_lower, step_upper : two-sided bounds on one step: chi2.ppf((alpha/2, 1 - alpha/2), d).
    fraction_inside : fraction of steps whose NEES lies within the per-step bounds (1 - alpha
        expected).
    dof : d, the dimension of the error.
    n_steps : F.
    alpha : the test's significance level.

    The average bounds assume independent steps; a filter's errors are correlated in time, so the
    average of a consistent filter scatters more widely than these bounds suggest.
    """

    mean_nees: float
    lower: float
    upper: float
    step_lower: float
    step_upper: float
    fraction_inside: float
    dof: int
    n_steps: int
    alpha: float

    @property
    def consistent(self) -> bool:
        """Whether the average NEES lies within its bounds."""
        return self.lower <= self.mean_nees <= self.upper

    @property
    def overconfident(self) -> bool:
        """Whether the average NEES is above its upper bound (covariances too small)."""
        return self.mean_nees > self.upper


def nees_summary(
    nees_values: np.ndarray, dof: int, alpha: float = KalmanConfig().alpha
) -> NeesSummary:
    """Summarise NEES values against chi-square bounds.

    Parameters
    ----------
    nees_values : (F,) NEES of each step, for errors of dimension `dof`.
    dof : d, the dimension of the errors.
    alpha : significance level of the two-sided test (0.05 gives 95% bounds).
    """
    v = np.asarray(nees_values, dtype=float)
    if v.ndim != 1 or len(v) == 0:
        raise ValueError(f"nees_summary: expected (F,) values with F > 0, got {v.shape}")
    if not 0.0 < alpha < 1.0 or dof < 1:
        raise ValueError(f"nees_summary: need 0 < alpha < 1 and dof >= 1, got {alpha}, {dof}")
    F = len(v)
    lo, hi = chi2.ppf([alpha / 2, 1 - alpha / 2], F * dof) / F
    step_lo, step_hi = chi2.ppf([alpha / 2, 1 - alpha / 2], dof)
    inside = np.mean((v >= step_lo) & (v <= step_hi))
    return NeesSummary(
        mean_nees=float(np.mean(v)),
        lower=float(lo),
        upper=float(hi),
        step_lower=float(step_lo),
        step_upper=float(step_hi),
        fraction_inside=float(inside),
        dof=int(dof),
        n_steps=F,
        alpha=float(alpha),
    )


def covariance_ellipse(C_xy: np.ndarray, n_sigma: float = 2.0, n: int = 60) -> np.ndarray:
    """(n, 2) boundary of the n-sigma ellipse of a (2, 2) covariance, centred at the origin
    (the figures of Table 2's predictions and of the filter's trajectories both draw it)."""
    C_xy = np.asarray(C_xy, dtype=np.float64)
    w, V = np.linalg.eigh(0.5 * (C_xy + C_xy.T))
    a = np.linspace(0.0, 2 * np.pi, n)
    circle = np.c_[np.cos(a), np.sin(a)]
    return n_sigma * (circle * np.sqrt(np.clip(w, 0.0, None))) @ V.T
