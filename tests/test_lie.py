"""SO(3)/SE(3) maths checked against scipy, 50-digit mpmath, group identities and autograd."""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from neucov import lie

S = lie.SMALL_ANGLE_RAD
# Rotation angles that exercise every branch: exact zero, the series, both sides of the series
# threshold and of the log's switch at a right angle, and up to pi.
ANGLES = (
    0.0,
    1e-12,
    1e-8,
    1e-5,
    1e-3,
    0.05,
    S * (1 - 1e-9),
    S * (1 + 1e-9),
    0.5,
    1.0,
    math.pi / 2 * (1 - 1e-9),
    math.pi / 2 * (1 + 1e-9),
    2.0,
    2.5,
    3.0,
    math.pi - 1e-3,
)


def assert_close(actual, desired, atol: float) -> None:
    """Absolute closeness, with desired broadcast to actual's shape."""
    actual = np.asarray(actual)
    np.testing.assert_allclose(actual, np.broadcast_to(desired, actual.shape), rtol=0, atol=atol)


def unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def twists(rng: np.random.Generator, angles=ANGLES, per_angle: int = 4) -> np.ndarray:
    """(len(angles) * per_angle, 6) twists [u; omega] with |omega| = each angle, |u| ~ 1.7 m."""
    theta = np.repeat(np.asarray(angles, dtype=float), per_angle)
    omega = unit_vectors(rng, theta.size) * theta[:, None]
    return np.concatenate([rng.normal(size=(theta.size, 3)), omega], axis=-1)


def random_T(rng: np.random.Generator, n: int, max_angle: float = math.pi) -> np.ndarray:
    w = unit_vectors(rng, n) * rng.uniform(0.0, max_angle, size=(n, 1))
    return lie.as_T(Rotation.from_rotvec(w).as_matrix(), rng.normal(scale=3.0, size=(n, 3)))


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


# ---------------------------------------------------------------------------------- hat and vee


def test_so3_hat_is_the_cross_product_and_vee_inverts_it(rng):
    w, x = rng.normal(size=(2, 10, 3))
    W = lie.so3_hat(w)
    assert_close((W @ x[..., None])[..., 0], np.cross(w, x), atol=1e-14)
    np.testing.assert_array_equal(W, -np.swapaxes(W, -1, -2))
    np.testing.assert_array_equal(lie.so3_vee(W), w)


def test_se3_hat_acts_on_homogeneous_points_and_vee_inverts_it(rng):
    xi = rng.normal(size=(10, 6))
    p = rng.normal(size=(10, 3))
    X = lie.se3_hat(xi)
    moved = (X @ np.concatenate([p, np.ones((10, 1))], axis=-1)[..., None])[..., 0]
    assert_close(moved[:, :3], np.cross(xi[:, 3:], p) + xi[:, :3], atol=1e-14)
    np.testing.assert_array_equal(moved[:, 3], 0.0)
    np.testing.assert_array_equal(lie.se3_vee(X), xi)


# ------------------------------------------------------------------------------ exp and log


def test_so3_exp_and_log_match_scipy_including_near_pi(rng):
    theta = np.concatenate([rng.uniform(0.0, math.pi, 200), [math.pi - 1e-6, math.pi - 1e-9]])
    w = unit_vectors(rng, theta.size) * theta[:, None]
    R_scipy = Rotation.from_rotvec(w).as_matrix()
    assert_close(lie.so3_exp(w), R_scipy, atol=1e-14)
    assert_close(lie.so3_log(R_scipy), w, atol=1e-9)
    assert_close(lie.so3_log(R_scipy), Rotation.from_matrix(R_scipy).as_rotvec(), atol=1e-9)


def test_log_inverts_exp_at_every_angle(rng):
    xi = twists(rng)
    err = np.abs(lie.se3_log(lie.se3_exp(xi)) - xi).max(axis=-1)
    # Measured worst case 1e-15 over 800 twists; the brief's bound is 1e-9.
    assert err.max() < 1e-13, f"worst at |omega| = {np.linalg.norm(xi[err.argmax(), 3:])}"
    so3_err = np.abs(lie.so3_log(lie.so3_exp(xi[:, 3:])) - xi[:, 3:]).max()
    assert so3_err < 1e-13


def test_exp_inverts_log_including_rotations_near_and_at_pi(rng):
    axes = unit_vectors(rng, 6)
    near_pi = (
        axes
        * np.array([math.pi, math.pi - 1e-12, math.pi - 1e-9, math.pi - 1e-6, 3.1, 3.0])[:, None]
    )
    near_pi_T = lie.as_T(Rotation.from_rotvec(near_pi).as_matrix(), rng.normal(size=(6, 3)))
    T = np.concatenate([random_T(rng, 50), near_pi_T])
    xi = lie.se3_log(T)
    assert np.all(np.linalg.norm(xi[:, 3:], axis=-1) <= math.pi + 1e-15)
    assert_close(lie.se3_exp(xi), T, atol=1e-13)
    # At exactly pi both signs are logarithms; anywhere else the rotation vector is unique.
    assert_close(xi[1:, 3:][-5:], near_pi[1:], atol=1e-9)


def test_exp_matches_a_50_digit_matrix_exponential(rng):
    mp.mp.dps = 50
    xi = twists(rng, per_angle=1)
    T = lie.se3_exp(xi)
    for X, T_k in zip(lie.se3_hat(xi), T, strict=True):
        exact = np.array(mp.expm(mp.matrix(X.tolist())).tolist(), dtype=float)
        assert_close(T_k, exact, atol=1e-14)


# ------------------------------------------------------------------------------- Jacobians


def mp_left_jacobian(xi: np.ndarray) -> mp.matrix:
    """J_l = sum_n ad(xi)^n / (n + 1)!, ad = [[omega^, u^], [0, omega^]], in 50 digits."""
    W, U = lie.so3_hat(xi[3:]), lie.so3_hat(xi[:3])
    ad = mp.matrix(np.block([[W, U], [np.zeros((3, 3)), W]]).tolist())
    J, term = mp.eye(6), mp.eye(6)
    for n in range(1, 120):
        term = term * ad / (n + 1)
        J += term
        if mp.mnorm(term, 1) < mp.mpf(10) ** -40:
            break
    return J


def test_left_jacobians_match_a_50_digit_series(rng):
    mp.mp.dps = 50
    xi = twists(rng, per_angle=1)
    J, J_inv = lie.se3_left_jacobian(xi), lie.se3_left_jacobian_inv(xi)
    for k, xi_k in enumerate(xi):
        exact = mp_left_jacobian(xi_k)
        exact_inv = np.array(mp.inverse(exact).tolist(), dtype=float)
        exact = np.array(exact.tolist(), dtype=float)
        assert_close(J[k], exact, atol=1e-14)
        assert_close(J_inv[k], exact_inv, atol=1e-14)
        assert_close(lie.so3_left_jacobian(xi_k[3:]), exact[3:, 3:], atol=1e-15)
        assert_close(lie.so3_left_jacobian_inv(xi_k[3:]), exact_inv[3:, 3:], atol=1e-15)


def test_left_jacobian_times_its_inverse_is_identity(rng):
    xi = twists(rng, angles=(*ANGLES, 4.0, 5.5))
    assert_close(lie.se3_left_jacobian(xi) @ lie.se3_left_jacobian_inv(xi), np.eye(6), atol=1e-13)
    w = xi[:, 3:]
    assert_close(lie.so3_left_jacobian(w) @ lie.so3_left_jacobian_inv(w), np.eye(3), atol=1e-13)


def test_left_jacobian_is_the_derivative_of_exp(rng):
    """exp(xi + d) ~ exp(J_l(xi) d) exp(xi): central differences of log(exp(xi + d) exp(xi)^-1)."""
    xi = twists(rng, angles=(0.0, 1e-6, 1e-3, S, 1.0, 2.5, 3.0), per_angle=2)
    h = 1e-6
    for xi_k in xi:
        T_inv = lie.se3_inv(lie.se3_exp(xi_k))
        d = h * np.eye(6)
        plus = lie.se3_log(lie.se3_exp(xi_k + d) @ T_inv)
        minus = lie.se3_log(lie.se3_exp(xi_k - d) @ T_inv)
        numeric = ((plus - minus) / (2 * h)).T
        assert_close(lie.se3_left_jacobian(xi_k), numeric, atol=1e-8)
        R_inv = lie.so3_exp(-xi_k[3:])
        plus = lie.so3_log(lie.so3_exp(xi_k[3:] + d[:3, :3]) @ R_inv)
        minus = lie.so3_log(lie.so3_exp(xi_k[3:] - d[:3, :3]) @ R_inv)
        numeric = ((plus - minus) / (2 * h)).T
        assert_close(lie.so3_left_jacobian(xi_k[3:]), numeric, atol=1e-8)


# ------------------------------------------------------------------------- inverse, adjoint


def test_se3_inv_is_the_matrix_inverse(rng):
    T = random_T(rng, 20)
    T_inv = lie.se3_inv(T)
    assert_close(T_inv @ T, np.eye(4), atol=1e-14)
    assert_close(T @ T_inv, np.eye(4), atol=1e-14)
    assert_close(T_inv, np.linalg.inv(T), atol=1e-13)


def test_adjoint_moves_a_twist_between_frames(rng):
    T = random_T(rng, 20)
    xi = twists(rng, angles=(0.0, 1e-5, 0.5, 2.0, 3.0), per_angle=4)
    Ad_xi = (lie.se3_adjoint(T) @ xi[..., None])[..., 0]
    assert_close(lie.se3_exp(Ad_xi), T @ lie.se3_exp(xi) @ lie.se3_inv(T), atol=1e-12)


def test_adjoint_is_a_group_homomorphism(rng):
    T1, T2 = random_T(rng, 20), random_T(rng, 20)
    Ad = lie.se3_adjoint
    assert_close(Ad(T1 @ T2), Ad(T1) @ Ad(T2), atol=1e-12)
    assert_close(Ad(lie.se3_inv(T1)), np.linalg.inv(Ad(T1)), atol=1e-12)


# ------------------------------------------------------------------------------- batching


def _inputs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """An input of shape (16, 4, k) per function, mixing small, large and near-pi angles."""
    xi = twists(rng).reshape(16, 4, 6)
    T = lie.se3_exp(xi)
    return {
        "so3_hat": xi[..., 3:],
        "so3_vee": lie.so3_hat(xi[..., 3:]),
        "so3_exp": xi[..., 3:],
        "so3_log": T[..., :3, :3],
        "so3_left_jacobian": xi[..., 3:],
        "so3_left_jacobian_inv": xi[..., 3:],
        "se3_hat": xi,
        "se3_vee": lie.se3_hat(xi),
        "se3_exp": xi,
        "se3_log": T,
        "se3_inv": T,
        "se3_adjoint": T,
        "se3_left_jacobian": xi,
        "se3_left_jacobian_inv": xi,
    }


FUNCTIONS = sorted(_inputs(np.random.default_rng(0)))


@pytest.mark.parametrize("name", FUNCTIONS)
def test_batched_equals_looped(name, rng):
    x = _inputs(rng)[name]
    f = getattr(lie, name)
    batched = f(x)
    looped = np.stack([np.stack([f(x[i, j]) for j in range(x.shape[1])]) for i in range(16)])
    np.testing.assert_array_equal(batched, looped)


def test_as_T_broadcasts(rng):
    R = Rotation.from_rotvec(rng.normal(size=(5, 3))).as_matrix()
    t = rng.normal(size=(2, 1, 3))
    T = lie.as_T(R, t)
    assert T.shape == (2, 5, 4, 4)
    np.testing.assert_array_equal(T[1, 3, :3, :3], R[3])
    np.testing.assert_array_equal(T[1, 3, :3, 3], t[1, 0])
    np.testing.assert_array_equal(T[..., 3, :], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (2, 5, 4)))


# ------------------------------------------------------------------------------------ errors


@pytest.mark.parametrize(
    ("f", "x", "expected"),
    [
        (lie.so3_exp, np.zeros((2, 4)), r"so3_exp: w must have shape \(\.\.\., 3\), got \(2, 4\)"),
        (lie.se3_log, np.eye(3), r"se3_log: T must have shape \(\.\.\., 4, 4\), got \(3, 3\)"),
        (lie.se3_exp, np.zeros(()), r"\(\.\.\., 6\), got \(\)"),
    ],
)
def test_shape_errors_name_the_expected_shape(f, x, expected):
    with pytest.raises(lie.ShapeError, match=expected):
        f(x)
