"""ADE, FDE, pose error and NEES against hand-computed values and sampled Gaussians."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from neucov.kalman import ade, fde, nees, nees_summary, pose_error


def test_ade_and_fde_by_hand():
    p_gt = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    p_est = p_gt + np.array([[0.0, 0, 0], [3, 4, 0], [1, 1, 1]])
    # Distances 0, 5 and sqrt(3).
    assert ade(p_est, p_gt) == pytest.approx((5 + np.sqrt(3)) / 3, abs=1e-15)
    assert fde(p_est, p_gt) == pytest.approx(np.sqrt(3), abs=1e-15)
    with pytest.raises(ValueError, match=r"\(F, 3\)"):
        ade(p_est[:, :2], p_gt[:, :2])


def test_nees_by_hand():
    e = np.array([[1.0, 2.0], [1.0, 1.0]])
    P = np.array([np.diag([1.0, 4.0]), [[2.0, 1.0], [1.0, 2.0]]])
    # [1, 2] diag(1, 4)^-1 [1, 2] = 1 + 1 = 2;  [1, 1] (1/3)[[2, -1], [-1, 2]] [1, 1] = 2/3.
    np.testing.assert_allclose(nees(e, P), [2.0, 2 / 3], rtol=1e-14)


def test_pose_error_recovers_a_right_perturbation():
    rng = np.random.default_rng(0)
    T_gt = np.tile(np.eye(4), (5, 1, 1))
    T_gt[:, :3, :3] = Rotation.random(5, random_state=1).as_matrix()
    T_gt[:, :3, 3] = rng.normal(size=(5, 3)) * 10
    # T_est = T_gt Exp(xi) with xi a pure translation u then a pure rotation omega, built without
    # neucov.lie: Exp([u; 0]) translates by u in the body frame, Exp([0; w]) rotates by Rot(w).
    u = rng.normal(size=(5, 3)) * 0.1
    w = rng.normal(size=(5, 3)) * 0.1
    D_u = np.tile(np.eye(4), (5, 1, 1))
    D_u[:, :3, 3] = u
    D_w = np.tile(np.eye(4), (5, 1, 1))
    D_w[:, :3, :3] = Rotation.from_rotvec(w).as_matrix()
    err_u = pose_error(T_gt @ D_u, T_gt)
    err_w = pose_error(T_gt @ D_w, T_gt)
    np.testing.assert_allclose(err_u, np.hstack([u, np.zeros((5, 3))]), atol=1e-12)
    np.testing.assert_allclose(err_w, np.hstack([np.zeros((5, 3)), w]), atol=1e-12)


def test_summary_bounds_and_a_consistent_sample():
    rng = np.random.default_rng(7)
    F, d = 400, 6
    A = rng.normal(size=(F, d, d))
    P = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(d)
    e = np.einsum("fij,fj->fi", np.linalg.cholesky(P), rng.standard_normal((F, d)))
    s = nees_summary(nees(e, P), d)
    assert s.lower == pytest.approx(chi2.ppf(0.025, F * d) / F)
    assert s.upper == pytest.approx(chi2.ppf(0.975, F * d) / F)
    assert s.step_upper == pytest.approx(chi2.ppf(0.975, d))
    assert s.consistent and not s.overconfident
    assert 0.92 < s.fraction_inside < 0.98
    # Claiming covariances four times too small makes the same errors inconsistent.
    s_small = nees_summary(nees(e, P / 4), d)
    assert s_small.overconfident and not s_small.consistent


def test_summary_fraction_inside_by_hand():
    # d = 1: per-step 95% bounds are (0.000982, 5.02); of [0.0001, 1, 2, 6] two lie inside.
    s = nees_summary(np.array([0.0001, 1.0, 2.0, 6.0]), 1)
    assert s.fraction_inside == 0.5
    assert s.mean_nees == pytest.approx(9.0001 / 4)
