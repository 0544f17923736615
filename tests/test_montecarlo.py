"""Covariance estimation, KL divergence and Monte Carlo trials end to end on a synthetic room."""

from __future__ import annotations

import numpy as np
import pytest
from test_open3d_engine import T_TRUE, room_problem

from neucov.errors import NeucovError
from neucov.generation.covariance import (
    estimate_covariance,
    is_pd,
    is_psd,
    trial_errors,
)
from neucov.generation.montecarlo import run_trials
from neucov.generation.perturb import initial_poses, sample_perturbations
from neucov.icp.engine import IcpBatchResult, IcpConfig, IcpProblem
from neucov.icp.open3d_engine import Open3dEngine
from neucov.lie import se3_exp

SIGMA_M = np.array([0.3, 0.3, 0.1])
SIGMA_DEG = np.array([1.0, 1.0, 3.0])


def _random_spd(rng, shape, scales):
    A = rng.normal(size=shape + (6, 6)) * scales
    return A @ np.swapaxes(A, -1, -2) + 1e-6 * np.eye(6)


def test_covariance_equals_hand_computation_and_np_cov():
    rng = np.random.default_rng(0)
    xi = rng.normal(0.1, [0.5, 0.4, 0.1, 0.02, 0.02, 0.05], size=(40, 6))
    fitness = rng.uniform(0.5, 1.0, 40)
    iterations = rng.integers(3, 30, 40)
    est = estimate_covariance(xi, fitness, iterations)
    hand = np.zeros((6, 6))
    for x in xi:
        hand += np.outer(x, x)
    np.testing.assert_allclose(est.cov, hand / 39, rtol=1e-13)
    np.testing.assert_allclose(est.mean, xi.sum(axis=0) / 40, rtol=1e-13)
    np.testing.assert_allclose(est.cov_centered, np.cov(xi.T), rtol=1e-12)
    # Uncentred = centred + n/(n-1) mean mean^T.
    np.testing.assert_allclose(
        est.cov, est.cov_centered + 40 / 39 * np.outer(est.mean, est.mean), rtol=1e-12
    )
    assert np.array_equal(est.cov, est.cov.T) and is_psd(est.cov)
    assert est.n_trials == 40
    assert est.mean_fitness == pytest.approx(fitness.mean())
    assert est.mean_iterations == pytest.approx(iterations.mean())


def test_frac_off_counts_translation_or_rotation_outliers():
    xi = np.zeros((10, 6))
    xi[0, 0] = 0.51  # translation off
    xi[1, :3] = [0.3, 0.3, 0.3]  # |u| = 0.52: off, though every component is below 0.5
    xi[2, 5] = np.deg2rad(2.1)  # rotation off
    xi[3, 3:] = np.deg2rad([1.2, 1.2, 1.2])  # |omega| = 2.08 deg: off
    xi[4, 0], xi[4, 3] = 0.49, np.deg2rad(1.9)  # both within
    est = estimate_covariance(xi, np.ones(10), np.ones(10))
    assert est.frac_off == pytest.approx(0.4)
    assert estimate_covariance(xi, np.ones(10), np.ones(10), off_m=0.6, off_deg=3).frac_off == 0


def test_estimate_rejects_bad_input():
    with pytest.raises(NeucovError, match="at least 2"):
        estimate_covariance(np.zeros((1, 6)), np.ones(1), np.ones(1))
    bad = np.zeros((3, 6))
    bad[1, 2] = np.nan
    with pytest.raises(NeucovError, match="trial 1"):
        estimate_covariance(bad, np.ones(3), np.ones(3))


def test_trial_errors_invert_a_right_perturbation():
    rng = np.random.default_rng(1)
    xi = rng.normal(0.0, [0.5, 0.5, 0.5, 0.1, 0.1, 0.1], size=(20, 6))
    T_gt = se3_exp(np.array([100.0, -40.0, 2.0, 0.1, 0.2, -1.0]))
    np.testing.assert_allclose(trial_errors(T_gt, T_gt @ se3_exp(xi)), xi, atol=1e-10)
    assert np.allclose(trial_errors(T_gt, np.repeat(T_gt[None], 3, axis=0)), 0.0, atol=1e-12)


def test_psd_and_pd_checks():
    rng = np.random.default_rng(3)
    P = _random_spd(rng, (2,), 1.0)
    singular = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 0.0])
    indefinite = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -1e-3])
    assert list(is_psd(np.stack([P[0], singular, indefinite]))) == [True, True, False]
    assert list(is_pd(np.stack([P[0], singular, indefinite]))) == [True, False, False]
    asym = P[0].copy()
    asym[0, 1] += 1e-3
    assert not is_psd(asym)


class _KnownErrors:
    """An engine double that returns T_gt exp(xi_known), whatever the start."""

    name = "known"

    def __init__(self, T_gt, xi_known):
        self.T_gt, self.xi_known = T_gt, xi_known
        self.seen = None

    def register(self, problem: IcpProblem, T_map_scan_init: np.ndarray) -> IcpBatchResult:
        self.seen = T_map_scan_init
        n = len(T_map_scan_init)
        return IcpBatchResult(
            self.T_gt @ se3_exp(self.xi_known), np.full(n, 0.9), np.full(n, 0.1), np.arange(n)
        )


def test_run_trials_wires_starts_errors_and_statistics():
    T_gt = se3_exp(np.array([5.0, 1.0, 0.0, 0.0, 0.0, 0.7]))
    xi_init = sample_perturbations(0, "00", 1, 6, SIGMA_M, SIGMA_DEG)
    xi_known = np.random.default_rng(4).normal(0.0, 0.01, size=(6, 6))
    engine = _KnownErrors(T_gt, xi_known)
    problem = room_problem(np.eye(4))
    mc = run_trials(problem, engine, xi_init, T_gt)
    np.testing.assert_allclose(engine.seen, initial_poses(xi_init, T_gt), atol=1e-15)
    np.testing.assert_allclose(mc.xi_err, xi_known, atol=1e-12)
    np.testing.assert_allclose(mc.estimate.cov, xi_known.T @ xi_known / 5, atol=1e-12)
    assert mc.engine == "known" and mc.seconds >= 0
    assert mc.estimate.mean_fitness == pytest.approx(0.9)
    assert mc.estimate.mean_iterations == pytest.approx(2.5)


def test_open3d_trials_converge_and_a_trial_alone_equals_its_batch_row():
    # The map frame is the scan frame here (T_gt = I), as for a local map.
    problem = room_problem(np.eye(4))
    engine = Open3dEngine(IcpConfig(max_correspondence_m=2.0, max_iterations=50))
    xi_init = sample_perturbations(3, "00", 10, 8, SIGMA_M, SIGMA_DEG)
    mc = run_trials(problem, engine, xi_init)
    assert np.all(np.abs(mc.xi_err[:, :3]) < 1e-3) and np.all(np.abs(mc.xi_err[:, 3:]) < 1e-4)
    assert mc.estimate.frac_off == 0.0 and mc.estimate.mean_fitness == pytest.approx(1.0)
    assert np.all(mc.iterations >= 2)
    assert np.all(np.linalg.norm(mc.xi_init - mc.xi_err, axis=1) > 0.05)  # ICP really moved

    alone = run_trials(
        problem,
        engine,
        np.vstack(
            [
                sample_perturbations(3, "00", 10, 1, SIGMA_M, SIGMA_DEG, first_trial=t)
                for t in (5, 2)
            ]
        ),
    )
    np.testing.assert_array_equal(alone.xi_init, mc.xi_init[[5, 2]])
    np.testing.assert_allclose(alone.xi_err, mc.xi_err[[5, 2]], atol=1e-12)
    np.testing.assert_array_equal(alone.iterations, mc.iterations[[5, 2]])


def test_open3d_trials_from_a_non_identity_ground_truth():
    problem = room_problem(T_TRUE)
    engine = Open3dEngine(IcpConfig(max_correspondence_m=2.0, max_iterations=50))
    xi_init = sample_perturbations(4, "02", 0, 4, SIGMA_M, SIGMA_DEG)
    mc = run_trials(problem, engine, xi_init, T_TRUE)
    assert np.all(np.linalg.norm(mc.xi_err, axis=1) < 1e-3)
