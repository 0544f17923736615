"""From Monte Carlo ICP trials to the paper's covariance Y, and checks of covariance matrices.

Error convention: the trial error is the right-perturbation twist xi_err = log(T_gt^-1 T_hat), so
T_hat = T_gt exp(xi_err) and the error lives in the scan frame. Twist order [u; omega]: metres,
then radians (axis-angle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neucov.errors import NeucovError
from neucov.generation.perturb import PerturbationConfig
from neucov.lie import se3_inv, se3_log

# The wrong-minimum thresholds default to the perturbation section's (declared there once).
_PERTURBATION = PerturbationConfig()

#: is_psd tolerance: an eigenvalue counts as negative below -PSD_RTOL * max|eigenvalue|.
PSD_RTOL = 1e-10


@dataclass(frozen=True)
class CovarianceEstimate:
    """The covariance of one reference scan, estimated from n trials.

    cov : (6, 6) the paper's Y = 1/(n-1) sum_i xi_i xi_i^T (uncentred), [u; omega] order.
    mean : (6,) mean trial error.
    cov_centered : (6, 6) the sample covariance about the mean (np.cov).
    n_trials : number of trials n.
    frac_off : fraction of trials whose translation error exceeds off_m or whose rotation error
        exceeds off_deg (ICP ended in a wrong minimum).
    mean_fitness : mean Open3D fitness (inlier fraction) of the final poses.
    mean_iterations : mean ICP iterations per trial.
    cov_converged : (6, 6) Y of the converged trials only, 1/(n_c - 1) sum xi xi^T over the
        trials that are not "off" (uncentred like Y); NaN when fewer than 2 converged.
    n_converged : number of converged trials n_c.
    p_wrong_minimum : estimated probability that ICP ends in a wrong minimum from this start
        distribution: the fraction of "off" trials (the criterion of frac_off, which it equals).
    """

    cov: np.ndarray
    mean: np.ndarray
    cov_centered: np.ndarray
    n_trials: int
    frac_off: float
    mean_fitness: float
    mean_iterations: float
    cov_converged: np.ndarray | None = None
    n_converged: int = 0
    p_wrong_minimum: float = float("nan")


def trial_errors(T_gt: np.ndarray, T_hat: np.ndarray) -> np.ndarray:
    """Errors of the ICP results, xi_err = log(T_gt^-1 T_hat).

    Parameters
    ----------
    T_gt : (4, 4) ground-truth T_map_scan (the identity for a local map in scan k's frame).
    T_hat : (n, 4, 4) ICP results T_map_scan.

    Returns
    -------
    (n, 6) twists [u (m); omega (rad)] in the scan frame.
    """
    T_gt = np.asarray(T_gt, dtype=np.float64)
    T_hat = np.asarray(T_hat, dtype=np.float64)
    if T_gt.shape != (4, 4):
        raise ValueError(f"trial_errors: T_gt must be (4, 4), got {T_gt.shape}")
    if T_hat.ndim != 3 or T_hat.shape[1:] != (4, 4):
        raise ValueError(f"trial_errors: T_hat must be (n, 4, 4), got {T_hat.shape}")
    return se3_log(se3_inv(T_gt)[None] @ T_hat)


def estimate_covariance(
    xi_err: np.ndarray,
    fitness: np.ndarray,
    iterations: np.ndarray,
    off_m: float = _PERTURBATION.wrong_minimum_m,
    off_deg: float = _PERTURBATION.wrong_minimum_deg,
) -> CovarianceEstimate:
    """The paper's covariance and the statistics stored with it.

    Parameters
    ----------
    xi_err : (n, 6) trial errors [u (m); omega (rad)], n >= 2.
    fitness : (n,) final fitness of each trial.
    iterations : (n,) ICP iterations of each trial.
    off_m, off_deg : a trial is "off" when |u| > off_m or |omega| > off_deg (degrees).
    """
    xi = np.asarray(xi_err, dtype=np.float64)
    if xi.ndim != 2 or xi.shape[1] != 6:
        raise ValueError(f"estimate_covariance: xi_err must be (n, 6), got {xi.shape}")
    n = len(xi)
    if n < 2:
        raise NeucovError(f"estimate_covariance: need at least 2 trials, got {n}")
    if not np.all(np.isfinite(xi)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(xi), axis=1))[0])
        raise NeucovError(f"estimate_covariance: trial {bad} has a non-finite error {xi[bad]}")
    fitness = np.asarray(fitness, dtype=np.float64)
    iterations = np.asarray(iterations, dtype=np.float64)
    if fitness.shape != (n,) or iterations.shape != (n,):
        raise ValueError(
            f"estimate_covariance: fitness {fitness.shape} and iterations {iterations.shape} "
            f"must both be ({n},)"
        )
    cov = xi.T @ xi / (n - 1)
    off = wrong_minimum(xi, off_m, off_deg)
    good = xi[~off]
    n_c = len(good)
    cov_converged = good.T @ good / (n_c - 1) if n_c >= 2 else np.full((6, 6), np.nan)
    return CovarianceEstimate(
        cov=0.5 * (cov + cov.T),
        mean=xi.mean(axis=0),
        cov_centered=np.cov(xi, rowvar=False),
        n_trials=n,
        frac_off=float(off.mean()),
        mean_fitness=float(fitness.mean()),
        mean_iterations=float(iterations.mean()),
        cov_converged=0.5 * (cov_converged + cov_converged.T),
        n_converged=n_c,
        p_wrong_minimum=float(off.mean()),
    )


def wrong_minimum(
    xi_err: np.ndarray,
    off_m: float = _PERTURBATION.wrong_minimum_m,
    off_deg: float = _PERTURBATION.wrong_minimum_deg,
) -> np.ndarray:
    """(n,) bool: the trial ended in a wrong minimum, |u| > off_m or |omega| > off_deg.

    The documented criterion of ``p_wrong_minimum``: norms of the translation (metres) and
    rotation (axis-angle, compared in degrees) halves of the error twist [u; omega].
    """
    xi = np.asarray(xi_err, dtype=np.float64)
    return (np.linalg.norm(xi[:, :3], axis=1) > off_m) | (
        np.linalg.norm(xi[:, 3:], axis=1) > np.deg2rad(off_deg)
    )


def _is_pd_single(y: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(y)
    except np.linalg.LinAlgError:
        return False
    return True


def is_psd(Y: np.ndarray, rtol: float = PSD_RTOL, sym_rtol: float = 1e-9) -> np.ndarray:
    """Whether each matrix is symmetric positive semi-definite, within tolerances.

    Parameters
    ----------
    Y : (..., d, d).
    rtol : eigenvalues down to -rtol * max|eigenvalue| count as zero.
    sym_rtol : |Y - Y^T| may reach sym_rtol * max|Y|.

    Returns
    -------
    (...) bool.
    """
    Y = np.asarray(Y, dtype=np.float64)
    scale = np.max(np.abs(Y), axis=(-2, -1))
    sym = np.max(np.abs(Y - np.swapaxes(Y, -1, -2)), axis=(-2, -1)) <= sym_rtol * scale
    eig = np.linalg.eigvalsh(0.5 * (Y + np.swapaxes(Y, -1, -2)))
    lim = rtol * np.max(np.abs(eig), axis=-1)
    return sym & (eig[..., 0] >= -lim)


def is_pd(Y: np.ndarray) -> np.ndarray:
    """Whether each matrix of (..., d, d) is positive definite (its Cholesky factor exists)."""
    Y = np.asarray(Y, dtype=np.float64)
    flat = Y.reshape(-1, Y.shape[-2], Y.shape[-1])
    return np.array([_is_pd_single(y) for y in flat], dtype=bool).reshape(Y.shape[:-2])
