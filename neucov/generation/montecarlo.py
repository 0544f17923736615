"""Monte Carlo trials of one reference scan: perturbed starts -> ICP -> errors -> covariance."""

from __future__ import annotations

import time
from collections.abc import Sequence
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
    problem: IcpProblem | Sequence[IcpProblem],
    engine: IcpEngine,
    xi_init: np.ndarray,
    T_gt: np.ndarray | None = None,
    off_m: float = PerturbationConfig().wrong_minimum_m,
    off_deg: float = PerturbationConfig().wrong_minimum_deg,
) -> MonteCarloResult:
    """Run ICP from every perturbed start and estimate the error covariance.

    Parameters
    ----------
    problem : scan and map (for a local map, the map frame is the scan's frame); or K problems,
        the same scan against K realisations of its prior map (`LocalMapConfig.map_draws`):
        trial i registers against problem i mod K, so Y marginalises the map's error as well as
        the start's. One problem is the case K = 1.
    engine : any IcpEngine.
    xi_init : (n, 6) perturbations from :func:`neucov.generation.perturb.sample_perturbations`,
        n >= 2.
    T_gt : (4, 4) ground-truth T_map_scan; the identity (the default) for a local map.
    off_m, off_deg : thresholds of a trial that ended in a wrong minimum (estimate.frac_off).
    """
    T_gt = np.eye(4) if T_gt is None else np.asarray(T_gt, dtype=np.float64)
    xi_init = np.asarray(xi_init, dtype=np.float64)
    problems = [problem] if isinstance(problem, IcpProblem) else list(problem)
    if not 1 <= len(problems) <= len(xi_init):
        raise ValueError(
            f"run_trials: {len(problems)} map realisations for {len(xi_init)} trials; each "
            "realisation needs at least one trial"
        )
    T_init = initial_poses(xi_init, T_gt)
    n, k = len(xi_init), len(problems)
    T_hat = np.empty((n, 4, 4))
    fitness, inlier_rmse, iterations = np.empty(n), np.empty(n), np.empty(n, dtype=np.int64)
    seconds = 0.0
    for d, p in enumerate(problems):
        rows = slice(d, n, k)
        start = time.perf_counter()
        batch = engine.register(p, T_init[rows])
        seconds += time.perf_counter() - start
        T_hat[rows], fitness[rows] = batch.T_map_scan, batch.fitness
        inlier_rmse[rows], iterations[rows] = batch.inlier_rmse, batch.iterations
    xi_err = trial_errors(T_gt, T_hat)
    estimate = estimate_covariance(xi_err, fitness, iterations, off_m, off_deg)
    return MonteCarloResult(
        xi_init=xi_init,
        xi_err=xi_err,
        fitness=fitness,
        inlier_rmse=inlier_rmse,
        iterations=iterations,
        estimate=estimate,
        seconds=seconds,
        engine=engine.name,
    )
