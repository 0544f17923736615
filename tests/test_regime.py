"""Start-distribution regimes: hashes, the converged covariance and p_wrong_minimum, the
one-step prediction error against closed forms, and the refusal to mix regimes."""

from __future__ import annotations

import numpy as np
import pytest

from neucov.config import build_config
from neucov.evaluation.prediction_error import prediction_errors
from neucov.generation import ProblemBuilder, RegimeMismatchError, check_regime
from neucov.generation.covariance import estimate_covariance
from neucov.icp.factory import make_engine


def test_each_regime_has_its_own_config_hash():
    paper = build_config({"perturbation": {"regime": "paper"}})
    deploy = build_config({"perturbation": {"regime": "deployment"}})
    assert paper.result_hash() != deploy.result_hash()


def test_converged_covariance_and_wrong_minimum_probability():
    rng = np.random.default_rng(0)
    good = rng.normal(scale=[0.02, 0.02, 0.01, 1e-3, 1e-3, 2e-3], size=(90, 6))
    far = rng.normal(scale=[3.0, 3.0, 0.5, 0.1, 0.1, 0.3], size=(10, 6))
    far[:, 0] += 5.0  # surely beyond 0.5 m
    xi = np.concatenate([good[:45], far, good[45:]])
    est = estimate_covariance(xi, np.ones(100), np.ones(100), off_m=0.5, off_deg=2.0)
    expected = np.einsum("ni,nj->ij", good, good) / (len(good) - 1)
    np.testing.assert_allclose(est.cov_converged, expected, rtol=1e-12)
    assert est.n_converged == 90
    assert est.p_wrong_minimum == pytest.approx(0.1)
    # The paper's Y keeps every trial: it is far larger than the converged covariance.
    assert est.cov[0, 0] > 100 * est.cov_converged[0, 0]
    # A rotation-only wrong minimum counts too (3 deg about z).
    xi2 = good.copy()
    xi2[0, 5] = np.deg2rad(3.0)
    assert estimate_covariance(xi2, np.ones(90), np.ones(90)).n_converged == 89


def test_too_few_converged_trials_give_nan_not_a_made_up_matrix():
    xi = np.zeros((5, 6))
    xi[:4, 0] = 2.0
    est = estimate_covariance(xi, np.ones(5), np.ones(5))
    assert est.n_converged == 1 and np.isnan(est.cov_converged).all()


def _straight_drive(n: int, dt: float, v: float):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = v * dt * np.arange(n)
    return T, dt * np.arange(n)


def test_prediction_error_is_zero_for_an_exact_imu_and_half_b_dt2_with_an_accel_bias():
    g = 9.80665
    T, t = _straight_drive(40, 0.1, 10.0)
    gyro = np.zeros((40, 3))
    accel = np.tile([0.0, 0.0, g], (40, 1))  # specific force at rest in z-up world
    err = prediction_errors(T, t, gyro, accel, gravity_mps2=g)
    assert np.abs(err.errors).max() < 1e-9
    b = 0.3
    biased = prediction_errors(T, t, gyro, accel + [b, 0.0, 0.0], gravity_mps2=g)
    # Start from the true state, constant specific-force error b over dt: dx = b dt^2 / 2.
    np.testing.assert_allclose(biased.errors[1:-1, 0], 0.5 * b * 0.1**2, rtol=1e-6)
    assert biased.sigma_m[0] == pytest.approx(0.5 * b * 0.01, rel=0.05)
    # A yaw-rate bias w over dt turns the prediction by w dt about z.
    w = 0.01
    turned = prediction_errors(T, t, gyro + [0.0, 0.0, w], accel, gravity_mps2=g)
    np.testing.assert_allclose(turned.errors[1:-1, 5], w * 0.1, rtol=1e-6)
    assert turned.sigma_deg[2] == pytest.approx(np.rad2deg(w * 0.1), rel=0.05)


def test_a_regime_mismatch_is_refused_and_a_match_or_unknown_passes():
    check_regime("deployment", "deployment", "model m")
    check_regime("deployment", [None, "deployment"], "table")
    with pytest.raises(RegimeMismatchError, match="regime \\['paper'\\].*'deployment'"):
        check_regime("deployment", ["deployment", "paper"], "covariances table")


def _measurement_nees(sim_root, regime: str, sigma_m, sigma_deg, n_trials: int) -> np.ndarray:
    """Per frame: the Monte Carlo covariance Y of `regime`, and one independent ICP run from a
    start drawn like the deployment's (a different seed than the trials). Returns (F, 2): the
    NEES of each error against Y plus the floor, and the effective rank tr((Y + F)^-1 Y)."""
    from neucov.datasets import KittiOdometryReader
    from neucov.generation import job as generate
    from neucov.generation.montecarlo import run_trials
    from neucov.generation.perturb import sample_perturbations
    from neucov.learning.loss import RESOLUTION_VAR

    cfg = build_config({
        "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
        "perturbation": {"regime": regime, "n_trials": n_trials, "sigma_m": sigma_m,
                         "sigma_deg": sigma_deg},
        "icp": {"engine": "fast", "max_iterations": 30},
        "generation": {"icp_threads": 1, "store_trials": False},
    })  # fmt: skip
    reader = KittiOdometryReader(sim_root, "00")
    frames = [f for f in reader.frames if reader.has_scan(f)]
    engine = make_engine(cfg.icp, cfg.generation.icp_threads)
    builder = ProblemBuilder(reader, cfg.local_map, cfg.seed)
    values = []
    for frame in frames[4:24]:
        row, _ = generate.process_frame(frame, builder, cfg, engine)
        Y = np.asarray(row["cov"]).reshape(6, 6) + np.diag(RESOLUTION_VAR)
        # The deployment start: the same law as the deployment trials, an independent draw.
        xi0 = sample_perturbations(99, "00", frame, 1, DEPLOY_M, DEPLOY_DEG)
        from neucov.generation import localmap
        from neucov.icp.engine import IcpProblem

        lm = cfg.local_map
        nb = localmap.local_map_frames(frame, frames, lm.n_prev, lm.n_next, lm.edge_policy)
        lmap = localmap.build_local_map(
            frame,
            {f: builder.scan(f) for f in nb},
            {f: reader.pose(f) for f in [frame, *nb]},
            nb,
            lm,
        )
        problem = IcpProblem(localmap.voxel_down_sample(builder.scan(frame), lm.scan_voxel_m),
                             lmap.points, lmap.normals)  # fmt: skip
        e = run_trials(problem, engine, np.vstack([xi0, xi0])).xi_err[0]
        Y_raw = np.asarray(row["cov"]).reshape(6, 6)
        values.append(
            (float(e @ np.linalg.solve(Y, e)), float(np.trace(np.linalg.solve(Y, Y_raw))))
        )
    return np.asarray(values)


DEPLOY_M, DEPLOY_DEG = (0.05, 0.05, 0.02), (0.3, 0.3, 0.5)


def test_with_the_start_distribution_matched_the_oracle_nees_is_inside_its_bounds(sim_root):
    """ICP errors from deployment-like starts, normalised by the deployment regime's Monte Carlo
    covariance (plus the resolution floor), are inside the chi-square bounds of that covariance.

    The Monte Carlo covariances are nearly rank-deficient (trials from centimetre starts end on
    one minimum), so the expected NEES of a frame is its covariance's effective rank
    tr((Y + F)^-1 Y), 6 only when Y is full rank; the bounds are chi-square with the summed
    ranks as degrees of freedom (scipy.stats.chi2).
    """
    from scipy.stats import chi2

    deploy = _measurement_nees(sim_root, "deployment", DEPLOY_M, DEPLOY_DEG, 100)
    n = len(deploy)
    lower, upper = chi2.ppf([0.025, 0.975], deploy[:, 1].sum()) / n
    assert lower <= deploy[:, 0].mean() <= upper, (deploy.round(2), lower, upper)
    # The bounds can fail: the same errors against a covariance 100 x too wide fall below them.
    assert deploy[:, 0].mean() / 100 < lower
