"""Closed-form covariances: derivatives against finite differences, Censi against Monte Carlo ICP,
and the corridor's unconstrained axis."""

from __future__ import annotations

import numpy as np
import pytest
from reference_kl import kl_reference
from test_open3d_engine import room

from neucov.errors import NeucovError
from neucov.generation.closed_forms import (
    censi_covariance,
    find_correspondences,
    hessian_covariance,
    mixed_derivatives,
)
from neucov.generation.covariance import is_psd
from neucov.icp.engine import IcpConfig, IcpProblem
from neucov.icp.open3d_engine import Open3dEngine
from neucov.lie import se3_exp, se3_log

SIGMA_M = 0.02
T_POSE = se3_exp(np.array([0.4, -0.3, 0.2, 0.05, -0.03, 0.2]))


def _problem(noise_m: float, seed: int = 0, n_points: int = 1500) -> IcpProblem:
    """A room scan seen from T_POSE (the map is the room in the map frame, exact normals)."""
    map_points, map_normals = room(0.25)
    clean, _ = room(None, n_points=n_points, seed=seed, margin_m=0.5)
    noisy = clean + noise_m * np.random.default_rng(seed + 7).standard_normal(clean.shape)
    T_scan_map = np.linalg.inv(T_POSE)
    scan = noisy @ T_scan_map[:3, :3].T + T_scan_map[:3, 3]
    return IcpProblem(scan, map_points, map_normals)


def _cost_fn(problem: IcpProblem, T: np.ndarray, scan_index, map_index):
    """f(xi, scan) = sum_i (n_i . (T exp(xi) p_i - m_i))^2 with the pairs held fixed."""
    m = problem.map_points[map_index]
    n = problem.map_normals[map_index]

    def f(xi: np.ndarray, scan: np.ndarray | None = None) -> float:
        p = (problem.scan_points if scan is None else scan)[scan_index]
        Tx = T @ se3_exp(xi)
        r = np.einsum("ij,ij->i", n, p @ Tx[:3, :3].T + Tx[:3, 3] - m)
        return float(r @ r)

    return f


def _fd_hessian(f, h: float = 1e-4) -> np.ndarray:
    H = np.zeros((6, 6))
    E = np.eye(6) * h
    for a in range(6):
        for b in range(6):
            H[a, b] = (f(E[a] + E[b]) - f(E[a] - E[b]) - f(E[b] - E[a]) + f(-E[a] - E[b])) / (
                4 * h * h
            )
    return H


def test_jacobians_match_finite_differences_of_the_residuals():
    problem = _problem(SIGMA_M)
    c = find_correspondences(problem, T_POSE, 0.5)
    assert len(c.residuals) == len(problem.scan_points)
    m = problem.map_points[c.map_index]
    n = problem.map_normals[c.map_index]
    p = problem.scan_points[c.scan_index]

    def residuals(xi):
        Tx = T_POSE @ se3_exp(xi)
        return np.einsum("ij,ij->i", n, p @ Tx[:3, :3].T + Tx[:3, 3] - m)

    np.testing.assert_allclose(residuals(np.zeros(6)), c.residuals, atol=1e-12)
    h = 1e-6
    J_fd = np.column_stack([(residuals(h * e) - residuals(-h * e)) / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(c.jacobians, J_fd, atol=1e-7)


def test_gauss_newton_and_full_hessians_match_finite_differences():
    clean = _problem(0.0)
    c = find_correspondences(clean, T_POSE, 0.5)
    f = _cost_fn(clean, T_POSE, c.scan_index, c.map_index)
    H_fd = _fd_hessian(f)
    # Noise-free: residuals vanish, so the cost's Hessian is exactly 2 sum J^T J.
    hess = hessian_covariance(clean, T_POSE, 0.5)
    np.testing.assert_allclose(2.0 * hess.hessian, H_fd, rtol=1e-5, atol=1e-5 * np.abs(H_fd).max())

    noisy = _problem(0.05)
    c = find_correspondences(noisy, T_POSE, 0.5)
    f = _cost_fn(noisy, T_POSE, c.scan_index, c.map_index)
    H_fd = _fd_hessian(f)
    censi = censi_covariance(noisy, T_POSE, 0.5, sigma_point_m=0.05, sigma_map_m=0.0)
    tol = 1e-5 * np.abs(H_fd).max()
    np.testing.assert_allclose(censi.hessian, H_fd, atol=tol)
    # The residual terms are what tell the full Hessian from Gauss-Newton here.
    gn = 2.0 * hessian_covariance(noisy, T_POSE, 0.5).hessian
    assert np.abs(gn - H_fd).max() > 10 * tol


def test_mixed_derivatives_match_finite_differences():
    problem = _problem(0.05, n_points=400)
    c = find_correspondences(problem, T_POSE, 0.5)
    f = _cost_fn(problem, T_POSE, c.scan_index, c.map_index)
    B_scan, B_map = mixed_derivatives(problem, T_POSE, c)
    h_xi, h_p = 1e-5, 1e-4

    def grad(scan):
        return np.array([(f(h_xi * e, scan) - f(-h_xi * e, scan)) / (2 * h_xi) for e in np.eye(6)])

    for i in (0, 57, 311):
        row = c.scan_index[i]
        fd = np.zeros((6, 3))
        for axis in range(3):
            plus, minus = problem.scan_points.copy(), problem.scan_points.copy()
            plus[row, axis] += h_p
            minus[row, axis] -= h_p
            fd[:, axis] = (grad(plus) - grad(minus)) / (2 * h_p)
        np.testing.assert_allclose(B_scan[i], fd, atol=1e-4 * np.abs(fd).max())
    # The map side: the gradient of f with respect to m_i is -2 r_i n_i; its xi-derivative.
    J = c.jacobians
    n = problem.map_normals[c.map_index]
    np.testing.assert_allclose(B_map, -2.0 * J[:, :, None] * n[:, None, :], atol=1e-12)


def test_censi_agrees_with_monte_carlo_icp():
    # 250 noise draws of the scan points, ICP started at the ground truth (T = I) each time.
    map_points, map_normals = room(0.25)
    clean, _ = room(None, n_points=3000, seed=0, margin_m=0.5)
    rng = np.random.default_rng(1)
    engine = Open3dEngine(IcpConfig(max_correspondence_m=0.5), count_iterations=False)
    T_hat = []
    for _ in range(250):
        problem = IcpProblem(
            clean + SIGMA_M * rng.standard_normal(clean.shape), map_points, map_normals
        )
        T_hat.append(engine.register(problem, np.eye(4)[None]).T_map_scan[0])
    mc = np.cov(se3_log(np.array(T_hat)), rowvar=False)

    censi = censi_covariance(problem, np.eye(4), 0.5, sigma_point_m=SIGMA_M, sigma_map_m=0.0)
    hess = hessian_covariance(problem, np.eye(4), 0.5)
    assert censi.n_correspondences == 3000 and censi.n_floored == 0
    assert hess.sigma_m == pytest.approx(SIGMA_M, rel=0.05)
    assert is_psd(censi.cov) and is_psd(hess.cov)
    # Sample variances of 250 draws scatter by about 9% (sqrt(2 / 250)).
    np.testing.assert_allclose(np.diag(mc) / np.diag(censi.cov), 1.0, atol=0.3)
    np.testing.assert_allclose(np.diag(mc) / np.diag(hess.cov), 1.0, atol=0.3)
    # Expected KL of a 250-sample covariance against the truth is about d(d+1)/(4n) = 0.04.
    assert float(kl_reference(mc, censi.cov)) < 0.15
    assert float(kl_reference(mc, hess.cov)) < 0.15


def _corridor(n: int, seed: int, end_wall: bool) -> tuple[np.ndarray, np.ndarray]:
    """Walls at y = +-2 m and a floor at z = -1.5 m, 60 m along x; optionally an end wall."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-30.0, 30.0, size=3 * n)
    walls_l = np.column_stack([x[:n], np.full(n, 2.0), rng.uniform(-1.5, 1.5, n)])
    walls_r = np.column_stack([x[n : 2 * n], np.full(n, -2.0), rng.uniform(-1.5, 1.5, n)])
    floor = np.column_stack([x[2 * n :], rng.uniform(-2.0, 2.0, n), np.full(n, -1.5)])
    points = [walls_l, walls_r, floor]
    normals = [
        np.tile([0.0, -1.0, 0.0], (n, 1)),
        np.tile([0.0, 1.0, 0.0], (n, 1)),
        np.tile([0.0, 0.0, 1.0], (n, 1)),
    ]
    if end_wall:
        k = n // 20
        points.append(
            np.column_stack([np.full(k, 30.0), rng.uniform(-2, 2, k), rng.uniform(-1.5, 1.5, k)])
        )
        normals.append(np.tile([-1.0, 0.0, 0.0], (k, 1)))
    return np.concatenate(points), np.concatenate(normals)


@pytest.mark.parametrize("end_wall", [False, True])
def test_corridor_axis_has_by_far_the_largest_variance(end_wall):
    map_points, map_normals = _corridor(4000, seed=0, end_wall=end_wall)
    scan, _ = _corridor(1000, seed=1, end_wall=end_wall)
    scan = scan + SIGMA_M * np.random.default_rng(2).standard_normal(scan.shape)
    problem = IcpProblem(scan, map_points, map_normals)
    for result in (
        hessian_covariance(problem, np.eye(4), 0.5),
        censi_covariance(problem, np.eye(4), 0.5, SIGMA_M, 0.0),
    ):
        var = np.diag(result.cov)
        assert np.isfinite(result.cov).all() and is_psd(result.cov)
        # A small end wall (5% of the points) leaves x 20 times looser than y and z (measured);
        # without it nothing constrains x and its eigenvalue of H is floored.
        assert var[0] > (10 if end_wall else 1e6) * max(var[1], var[2]), var
        assert result.n_floored == (0 if end_wall else 1)


def test_too_few_correspondences_raise():
    problem = _problem(0.0)
    far = se3_exp(np.array([100.0, 0, 0, 0, 0, 0]))
    with pytest.raises(NeucovError, match="correspondences"):
        hessian_covariance(problem, far, 0.5)
