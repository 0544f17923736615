"""Start-distribution regimes: hashes, the converged covariance and p_wrong_minimum, the
one-step prediction error against closed forms, and the refusal to mix regimes."""

from __future__ import annotations

import numpy as np
import pytest

from neucov.config import build_config
from neucov.covariance import estimate_covariance
from neucov.regime import RegimeMismatchError, check_regime, prediction_errors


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
