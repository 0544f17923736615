"""The linear Kalman filter against hand-computed numbers and against batch least squares."""

from __future__ import annotations

import numpy as np
import pytest

from neucov.errors import NeucovError
from neucov.kalman import GaussianState, KalmanFilter, kf_predict, kf_update


def test_constant_velocity_two_steps_by_hand():
    # State [position, velocity], dt = 1: F = [[1, 1], [0, 1]], Q = diag(0, 1); position
    # measurements z = 2, then 3.5, with R = 1. Worked out by hand:
    # step 1  predict x = [1, 1], P = [[2, 1], [1, 2]]
    #         update  y = 1, S = 3, K = [2/3, 1/3], x = [5/3, 4/3], P = [[2/3, 1/3], [1/3, 5/3]]
    # step 2  predict x = [3, 4/3], P = [[3, 2], [2, 8/3]]
    #         update  y = 1/2, S = 4, K = [3/4, 1/2], x = [27/8, 19/12],
    #                 P = [[3/4, 1/2], [1/2, 5/3]]
    F = np.array([[1.0, 1.0], [0.0, 1.0]])
    Q = np.diag([0.0, 1.0])
    H = np.array([[1.0, 0.0]])
    R = np.array([[1.0]])
    kf = KalmanFilter(np.array([0.0, 1.0]), np.eye(2))

    prior = kf.predict(F, Q)
    np.testing.assert_allclose(prior.x, [1, 1], atol=1e-15)
    np.testing.assert_allclose(prior.P, [[2, 1], [1, 2]], atol=1e-15)
    up = kf.update(H, R, np.array([2.0]))
    np.testing.assert_allclose(up.innovation, [1.0], atol=1e-15)
    np.testing.assert_allclose(up.innovation_cov, [[3.0]], atol=1e-15)
    np.testing.assert_allclose(up.gain[:, 0], [2 / 3, 1 / 3], atol=1e-15)
    np.testing.assert_allclose(kf.x, [5 / 3, 4 / 3], atol=1e-15)
    np.testing.assert_allclose(kf.P, [[2 / 3, 1 / 3], [1 / 3, 5 / 3]], atol=1e-15)
    assert up.nis == pytest.approx(1 / 3, abs=1e-15)

    prior = kf.predict(F, Q)
    np.testing.assert_allclose(prior.x, [3, 4 / 3], atol=1e-15)
    np.testing.assert_allclose(prior.P, [[3, 2], [2, 8 / 3]], atol=1e-14)
    up = kf.update(H, R, np.array([3.5]))
    np.testing.assert_allclose(up.gain[:, 0], [3 / 4, 1 / 2], atol=1e-15)
    np.testing.assert_allclose(kf.x, [27 / 8, 19 / 12], atol=1e-14)
    np.testing.assert_allclose(kf.P, [[3 / 4, 1 / 2], [1 / 2, 5 / 3]], atol=1e-14)
    assert up.nis == pytest.approx(1 / 16, abs=1e-15)


def test_without_process_noise_equals_batch_least_squares():
    # A 2-D constant-velocity target (state [x, y, vx, vy]) observed in position with a correlated
    # noise; with Q = 0 the filter's final state is the Gaussian posterior of the initial state
    # mapped forward, which batch weighted least squares gives in one solve.
    rng = np.random.default_rng(3)
    dt, n = 0.5, 12
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    R = np.array([[0.3, 0.1], [0.1, 0.2]])
    x0, P0 = np.array([1.0, -2.0, 0.5, 0.3]), np.diag([4.0, 4.0, 1.0, 1.0])
    z = [rng.normal(size=2) + [k, 0.5 * k] for k in range(1, n + 1)]

    kf = KalmanFilter(x0, P0)
    for zk in z:
        kf.predict(F, np.zeros((4, 4)))
        kf.update(H, R, zk)

    # Information form of the same problem, in terms of the initial state s0.
    A = [np.linalg.inv(P0)]
    b = [np.linalg.inv(P0) @ x0]
    Ri = np.linalg.inv(R)
    for k, zk in enumerate(z, start=1):
        Hk = H @ np.linalg.matrix_power(F, k)
        A.append(Hk.T @ Ri @ Hk)
        b.append(Hk.T @ Ri @ zk)
    cov0 = np.linalg.inv(sum(A))
    mean0 = cov0 @ sum(b)
    Fn = np.linalg.matrix_power(F, n)
    np.testing.assert_allclose(kf.x, Fn @ mean0, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(kf.P, Fn @ cov0 @ Fn.T, rtol=1e-10, atol=1e-12)


def test_update_rejects_an_indefinite_innovation_covariance():
    state = GaussianState(np.zeros(2), np.eye(2))
    with pytest.raises(NeucovError, match="positive definite"):
        kf_update(state, np.eye(2), -2 * np.eye(2), np.zeros(2))
    with pytest.raises(ValueError, match="expected F and Q"):
        kf_predict(state, np.eye(3), np.eye(3))
