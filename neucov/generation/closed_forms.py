"""Closed-form ICP covariances at a given pose, the baselines the learned covariance competes with.

Both use the project's error convention: T_hat = T exp(xi), xi = [u; omega] in the scan frame
(the convention of :func:`neucov.generation.covariance.trial_errors`, so they compare with
Monte Carlo covariances directly).

Point-to-plane cost with fixed correspondences (scan point p_i, map point m_i, map normal n_i):

    f(xi) = sum_i r_i(xi)^2,   r_i(xi) = n_i^T (R exp(xi) p_i + t - m_i).

With exp(xi) p = p + u + omega x p + O(|xi|^2), the Jacobian of r_i at xi = 0 is

    J_i = [a_i^T, (p_i x a_i)^T],   a_i = R^T n_i   (the normal in the scan frame),

since a^T (omega x p) = omega . (p x a). (The ordering p x a is the one for this right
perturbation; a x p would flip the sign of the rotation-translation coupling.)

Degenerate scenes (a corridor: no constraint along its axis) make H singular. Both functions
raise the eigenvalues of H below DEGENERATE_RTOL * max eigenvalue to that floor before
inverting, so an unobservable direction gets a very large finite variance. A pseudo-inverse was
rejected: it would give such a direction zero variance, the opposite of the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from neucov.errors import NeucovError
from neucov.icp.engine import IcpProblem
from neucov.lie import so3_hat

#: Eigenvalues of H below this fraction of the largest are raised to it (see module docstring).
DEGENERATE_RTOL = 1e-10


@dataclass(frozen=True)
class Correspondences:
    """Nearest-neighbour pairs at one pose.

    scan_index, map_index : (m,) int indices into the problem's scan and map points.
    residuals : (m,) metres, point-to-plane residuals r_i at the pose.
    jacobians : (m, 6) J_i = dr_i / dxi at xi = 0, [u; omega] order.
    """

    scan_index: np.ndarray
    map_index: np.ndarray
    residuals: np.ndarray
    jacobians: np.ndarray


@dataclass(frozen=True)
class ClosedFormCovariance:
    """A closed-form covariance and what it was computed from.

    cov : (6, 6) covariance of xi, [u; omega] order, metres and radians.
    hessian : (6, 6) the H that was inverted (before the eigenvalue floor).
    sigma_m : the noise level used: residual sigma (hessian method) or scan-point sigma (Censi).
    n_correspondences : number of pairs m.
    n_floored : eigenvalues of H raised to the degeneracy floor (0 in a well-constrained scene).
    """

    cov: np.ndarray
    hessian: np.ndarray
    sigma_m: float
    n_correspondences: int
    n_floored: int


def find_correspondences(
    problem: IcpProblem, T_map_scan: np.ndarray, max_correspondence_m: float
) -> Correspondences:
    """Exact nearest map point of every transformed scan point within max_correspondence_m."""
    T = np.asarray(T_map_scan, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"find_correspondences: T_map_scan must be (4, 4), got {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    q = problem.scan_points @ R.T + t
    dist, idx = cKDTree(problem.map_points).query(q, distance_upper_bound=max_correspondence_m)
    scan_index = np.flatnonzero(np.isfinite(dist))
    map_index = idx[scan_index]
    p = problem.scan_points[scan_index]
    n = problem.map_normals[map_index]
    residuals = np.einsum("ij,ij->i", n, q[scan_index] - problem.map_points[map_index])
    a = n @ R  # rows a_i = R^T n_i
    jacobians = np.concatenate([a, np.cross(p, a)], axis=1)
    return Correspondences(scan_index, map_index, residuals, jacobians)


def residual_hessians(
    problem: IcpProblem, T_map_scan: np.ndarray, c: Correspondences
) -> np.ndarray:
    """(m, 6, 6) second derivatives of r_i(xi) at xi = 0.

    From the second-order term of exp(xi) p, 1/2 (omega x (omega x p) + omega x u):
    d2r/du2 = 0, d2r/du domega = 1/2 [a]x, d2r/domega2 = 1/2 (a p^T + p a^T) - (a . p) I.
    """
    R = np.asarray(T_map_scan, dtype=np.float64)[:3, :3]
    p = problem.scan_points[c.scan_index]
    a = problem.map_normals[c.map_index] @ R
    Hr = np.zeros((len(p), 6, 6))
    Hr[:, :3, 3:] = 0.5 * so3_hat(a)
    Hr[:, 3:, :3] = np.swapaxes(Hr[:, :3, 3:], 1, 2)
    outer = a[:, :, None] * p[:, None, :]
    a_dot_p = np.einsum("ij,ij->i", a, p)
    Hr[:, 3:, 3:] = 0.5 * (outer + np.swapaxes(outer, 1, 2)) - a_dot_p[:, None, None] * np.eye(3)
    return Hr


def mixed_derivatives(
    problem: IcpProblem, T_map_scan: np.ndarray, c: Correspondences
) -> tuple[np.ndarray, np.ndarray]:
    """d2f / dz dxi of the cost f = sum r_i^2, for each scan point and each map point.

    Returns
    -------
    B_scan : (m, 6, 3) d2f / dxi dp_i = 2 (J_i^T a_i^T + r_i [0; -[a_i]x]), a_i = R^T n_i.
    B_map : (m, 6, 3) d2f / dxi dm_i = -2 J_i^T n_i^T.
    """
    R = np.asarray(T_map_scan, dtype=np.float64)[:3, :3]
    n = problem.map_normals[c.map_index]
    a = n @ R
    J = c.jacobians
    B_scan = 2.0 * J[:, :, None] * a[:, None, :]
    B_scan[:, 3:, :] -= 2.0 * c.residuals[:, None, None] * so3_hat(a)
    B_map = -2.0 * J[:, :, None] * n[:, None, :]
    return B_scan, B_map


def _floored_inverse(H: np.ndarray) -> tuple[np.ndarray, int]:
    """Inverse of a symmetric H with eigenvalues below DEGENERATE_RTOL * max raised to it."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    if not w[-1] > 0:
        raise NeucovError(f"closed-form covariance: H has no positive eigenvalue ({w})")
    floor = DEGENERATE_RTOL * w[-1]
    n_floored = int(np.sum(w < floor))
    w = np.maximum(w, floor)
    return (V / w) @ V.T, n_floored


def _checked(c: Correspondences, what: str) -> int:
    m = len(c.residuals)
    if m <= 6:
        raise NeucovError(f"{what}: only {m} correspondences within range, need more than 6")
    return m


def hessian_covariance(
    problem: IcpProblem, T_map_scan: np.ndarray, max_correspondence_m: float
) -> ClosedFormCovariance:
    """sigma_r^2 H^-1 with the Gauss-Newton H = sum J_i^T J_i, sigma_r^2 = sum r^2 / (m - 6).

    Parameters
    ----------
    problem : scan (scan frame) and map with normals (map frame).
    T_map_scan : (4, 4) the pose to evaluate at (the ground truth, or an ICP result).
    max_correspondence_m : pairs farther apart than this are dropped.
    """
    c = find_correspondences(problem, T_map_scan, max_correspondence_m)
    m = _checked(c, "hessian_covariance")
    H = c.jacobians.T @ c.jacobians
    sigma2 = float(c.residuals @ c.residuals) / (m - 6)
    H_inv, n_floored = _floored_inverse(H)
    return ClosedFormCovariance(sigma2 * H_inv, H, float(np.sqrt(sigma2)), m, n_floored)


def censi_covariance(
    problem: IcpProblem,
    T_map_scan: np.ndarray,
    max_correspondence_m: float,
    sigma_point_m: float | None = None,
    sigma_map_m: float | None = None,
) -> ClosedFormCovariance:
    """Censi (ICRA 2007): cov = H^-1 (d2f/dz dxi) Sigma_z (d2f/dz dxi)^T H^-1.

    f is the point-to-plane cost above; z are the scan points p_i (isotropic noise sigma_point_m)
    and the map points m_i (sigma_map_m); the normals are held fixed. H = d2f/dxi2 is the full
    Hessian, 2 sum (J_i^T J_i + r_i d2r_i/dxi2), and the mixed derivatives are
    d2f/dp_i dxi = 2 (J_i^T a_i^T + r_i [0; -[a_i]x]) and d2f/dm_i dxi = -2 J_i^T n_i^T.

    Parameters
    ----------
    sigma_point_m : scan-point noise; None estimates it from the residuals,
        sum r^2 / (m - 6) = sigma_point^2 + sigma_map^2 (each residual sees both).
    sigma_map_m : map-point noise; None takes it equal to sigma_point_m (or, when both are None,
        splits the residual variance equally between scan and map).
    """
    c = find_correspondences(problem, T_map_scan, max_correspondence_m)
    m = _checked(c, "censi_covariance")
    s2 = float(c.residuals @ c.residuals) / (m - 6)
    if sigma_point_m is None and sigma_map_m is None:
        var_p = var_m = 0.5 * s2
    elif sigma_point_m is None:
        var_m = float(sigma_map_m) ** 2
        var_p = max(s2 - var_m, 0.0)
    else:
        var_p = float(sigma_point_m) ** 2
        var_m = var_p if sigma_map_m is None else float(sigma_map_m) ** 2

    J = c.jacobians
    H = 2.0 * (
        J.T @ J + np.einsum("i,ijk->jk", c.residuals, residual_hessians(problem, T_map_scan, c))
    )
    B_p, B_m = mixed_derivatives(problem, T_map_scan, c)
    middle = var_p * np.einsum("ijk,ilk->jl", B_p, B_p) + var_m * np.einsum("ijk,ilk->jl", B_m, B_m)
    H_inv, n_floored = _floored_inverse(H)
    cov = H_inv @ middle @ H_inv
    return ClosedFormCovariance(0.5 * (cov + cov.T), H, float(np.sqrt(var_p)), m, n_floored)


def icp_result_pose(xi_err: np.ndarray) -> np.ndarray:
    """(4, 4) the ICP result of a trial in the local map's frame, where the ground truth is the
    identity: xi_err = log(T_gt^-1 T_hat) = log(T_hat). The closed forms "at the ICP result"
    are computed at this pose of the scan's first trial."""
    from neucov.lie import se3_exp

    return se3_exp(np.asarray(xi_err, dtype=np.float64))
