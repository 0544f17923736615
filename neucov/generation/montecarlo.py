"""Monte Carlo trials of one reference scan: perturbed starts -> ICP -> errors -> covariance."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from neucov.generation.covariance import CovarianceEstimate, estimate_covariance, trial_errors
from neucov.generation.perturb import PerturbationConfig, initial_poses
from neucov.icp.engine import IcpEngine, IcpProblem


@dataclass(frozen=True)
class MonteCarloResult:
    """The trials of one scan.

    xi_init : (n, 6) perturbations, T_init = exp(xi_init) T_gt, [u (m); omega (rad)].
    xi_err : (n, 6) errors log(T_gt^-1 T_hat), scan frame.
    fitness : (n,) final inlier fraction.
    inlier_rmse : (n,) metres.
    iterations : (n,) ICP iterations (-1 where the engine does not count them).
    estimate : the covariance and its statistics.
    seconds : wall-clock time of the ICP runs.
    engine : name of the engine that ran the trials.
    """

    xi_init: np.ndarray
    xi_err: np.ndarray
    fitness: np.ndarray
    inlier_rmse: np.ndarray
    iterations: np.ndarray
    estimate: CovarianceEstimate
    seconds: float
    engine: str


def run_trials(
    problem: IcpProblem,
    engine: IcpEngine,
    xi_init: np.ndarray,
    T_gt: np.ndarray | None = None,
    off_m: float = PerturbationConfig().wrong_minimum_m,
    off_deg: float = PerturbationConfig().wrong_minimum_deg,
) -> MonteCarloResult:
    """Run ICP from every perturbed start and estimate the error covariance.

    Parameters
    ----------
    problem : scan and map (for a local map, the map frame is the scan's frame).
    engine : any IcpEngine.
    xi_init : (n, 6) perturbations from :func:`neucov.generation.perturb.sample_perturbations`,
        n >= 2.
    T_gt : (4, 4) ground-truth T_map_scan; the identity (the default) for a local map.
    off_m, off_deg : thresholds of a trial that ended in a wrong minimum (estimate.frac_off).
    """
    T_gt = np.eye(4) if T_gt is None else np.asarray(T_gt, dtype=np.float64)
    xi_init = np.asarray(xi_init, dtype=np.float64)
    T_init = initial_poses(xi_init, T_gt)
    start = time.perf_counter()
    batch = engine.register(problem, T_init)
    seconds = time.perf_counter() - start
    xi_err = trial_errors(T_gt, batch.T_map_scan)
    estimate = estimate_covariance(xi_err, batch.fitness, batch.iterations, off_m, off_deg)
    return MonteCarloResult(
        xi_init=xi_init,
        xi_err=xi_err,
        fitness=np.asarray(batch.fitness, dtype=np.float64),
        inlier_rmse=np.asarray(batch.inlier_rmse, dtype=np.float64),
        iterations=np.asarray(batch.iterations),
        estimate=estimate,
        seconds=seconds,
        engine=engine.name,
    )
