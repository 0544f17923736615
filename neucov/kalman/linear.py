"""The linear Kalman filter: prediction and Joseph-form update of a Gaussian state.

The error-state EKF of neucov.kalman.filter runs its measurement update through `kf_update`, so
the algebra is written (and tested against hand-computed numbers) once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neucov.errors import NeucovError


@dataclass(frozen=True)
class GaussianState:
    """Mean and covariance of a state.

    x : (n,) mean.
    P : (n, n) covariance, symmetric positive semi-definite.
    """

    x: np.ndarray
    P: np.ndarray

    def __post_init__(self) -> None:
        x, P = np.asarray(self.x), np.asarray(self.P)
        if x.ndim != 1 or P.shape != (x.size, x.size):
            raise ValueError(
                f"GaussianState: expected x (n,) and P (n, n), got x {x.shape}, P {P.shape}"
            )


@dataclass(frozen=True)
class KalmanUpdate:
    """One measurement update.

    state : the posterior.
    innovation : (m,) y = z - H x_prior.
    innovation_cov : (m, m) S = H P_prior H^T + R.
    gain : (n, m) K = P_prior H^T S^-1.
    nis : normalised innovation squared y^T S^-1 y (chi-square with m degrees of freedom when the
        filter is consistent).
    """

    state: GaussianState
    innovation: np.ndarray
    innovation_cov: np.ndarray
    gain: np.ndarray
    nis: float


def kf_predict(state: GaussianState, F: np.ndarray, Q: np.ndarray) -> GaussianState:
    """Propagate through x' = F x + w, w ~ N(0, Q).

    Parameters
    ----------
    state : prior, x (n,), P (n, n).
    F : (n, n) transition matrix.
    Q : (n, n) process-noise covariance.
    """
    F = np.asarray(F, dtype=float)
    Q = np.asarray(Q, dtype=float)
    n = state.x.size
    if F.shape != (n, n) or Q.shape != (n, n):
        raise ValueError(f"kf_predict: expected F and Q ({n}, {n}), got {F.shape}, {Q.shape}")
    P = F @ state.P @ F.T + Q
    return GaussianState(F @ state.x, 0.5 * (P + P.T))


def kf_update(state: GaussianState, H: np.ndarray, R: np.ndarray, z: np.ndarray) -> KalmanUpdate:
    """Condition on z = H x + v, v ~ N(0, R).

    The covariance uses the Joseph form (I - K H) P (I - K H)^T + K R K^T, which stays symmetric
    positive semi-definite when R is tiny next to P (ICP covariances span 1e-12 to 1e-1).

    Parameters
    ----------
    state : prior, x (n,), P (n, n).
    H : (m, n) measurement matrix.
    R : (m, m) measurement-noise covariance, positive definite.
    z : (m,) measurement.

    Raises
    ------
    NeucovError
        When the innovation covariance S is not positive definite.
    """
    H = np.asarray(H, dtype=float)
    R = np.asarray(R, dtype=float)
    z = np.asarray(z, dtype=float)
    n = state.x.size
    m = z.size
    if z.shape != (m,) or H.shape != (m, n) or R.shape != (m, m):
        raise ValueError(
            f"kf_update: expected z ({m},), H ({m}, {n}), R ({m}, {m}); "
            f"got z {z.shape}, H {H.shape}, R {R.shape}"
        )
    y = z - H @ state.x
    S = H @ state.P @ H.T + R
    S = 0.5 * (S + S.T)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError as err:
        raise NeucovError(
            f"kf_update: innovation covariance is not positive definite "
            f"(eigenvalues {np.linalg.eigvalsh(S)})"
        ) from err
    # K = P H^T S^-1 through the Cholesky factor: two triangular solves, no explicit inverse.
    PHt = state.P @ H.T
    K = np.linalg.solve(L.T, np.linalg.solve(L, PHt.T)).T
    w = np.linalg.solve(L, y)
    I_KH = np.eye(n) - K @ H
    P = I_KH @ state.P @ I_KH.T + K @ R @ K.T
    posterior = GaussianState(state.x + K @ y, 0.5 * (P + P.T))
    return KalmanUpdate(posterior, y, S, K, float(w @ w))


class KalmanFilter:
    """A linear Kalman filter that holds its current state.

    Parameters
    ----------
    x0 : (n,) initial mean.
    P0 : (n, n) initial covariance.
    """

    def __init__(self, x0: np.ndarray, P0: np.ndarray) -> None:
        self.state = GaussianState(np.asarray(x0, dtype=float), np.asarray(P0, dtype=float))

    @property
    def x(self) -> np.ndarray:
        """(n,) current mean."""
        return self.state.x

    @property
    def P(self) -> np.ndarray:
        """(n, n) current covariance."""
        return self.state.P

    def predict(self, F: np.ndarray, Q: np.ndarray) -> GaussianState:
        """Propagate through x' = F x + w, w ~ N(0, Q); returns the new state."""
        self.state = kf_predict(self.state, F, Q)
        return self.state

    def update(self, H: np.ndarray, R: np.ndarray, z: np.ndarray) -> KalmanUpdate:
        """Condition on z = H x + v, v ~ N(0, R); returns the update record."""
        result = kf_update(self.state, H, R, z)
        self.state = result.state
        return result
