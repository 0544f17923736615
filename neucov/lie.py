"""SO(3) and SE(3) in numpy: hat/vee, exp/log, inverse, adjoint and left Jacobians.

Twist order, for the whole project: ``xi = [u; omega]``, translation first (metres), then rotation
as an axis-angle vector (radians), as in the paper and in Barfoot's "State Estimation for
Robotics". Every 6-vector, 6x6 covariance, Jacobian and adjoint in neucov uses this order.

    exp(xi) = [[exp(omega^), J_l(omega) u], [0, 1]]
    Ad_T    = [[R, t^ R], [0, R]]              so that  exp(Ad_T xi) = T exp(xi) T^-1
    J_l(xi) = [[J_l(omega), Q(u, omega)], [0, J_l(omega)]]  so that
              exp(xi + d) ~ exp(J_l(xi) d) exp(xi)  for small d

Here ``x^`` is ``so3_hat(x)``. Every function is batched over arbitrary leading dimensions and
computes in float64. The scalar coefficients of the closed forms cancel catastrophically at small
angles; below ``SMALL_ANGLE_RAD`` they come from the Taylor series in ``SERIES`` instead.
"""

from __future__ import annotations

import math

import numpy as np

from neucov.errors import NeucovError

# The closed forms lose about eps / theta^k (Q's last coefficient: eps / theta) to cancellation;
# 6 series terms stay exact to float64 up to about 0.3 rad. Measured against 50-digit mpmath, both
# are within 1e-15 of the exact products around 0.2 rad, which is where they meet.
SMALL_ANGLE_RAD = 0.2
_N_TERMS = 6

# Taylor coefficients, in powers of t = theta^2, of the scalar functions of the closed forms.
SERIES = {
    # sin(theta) / theta
    "a": tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(_N_TERMS)),
    # (1 - cos(theta)) / theta^2
    "b": tuple((-1) ** k / math.factorial(2 * k + 2) for k in range(_N_TERMS)),
    # (theta - sin(theta)) / theta^3
    "c": tuple((-1) ** k / math.factorial(2 * k + 3) for k in range(_N_TERMS)),
    # (theta^2 + 2 cos(theta) - 2) / (2 theta^4)
    "q2": tuple((-1) ** k / math.factorial(2 * k + 4) for k in range(_N_TERMS)),
    # (2 theta - 3 sin(theta) + theta cos(theta)) / (2 theta^5)
    "q3": tuple((-1) ** k * (k + 1) / math.factorial(2 * k + 5) for k in range(_N_TERMS)),
    # (1 - (theta / 2) cot(theta / 2)) / theta^2, from the Bernoulli numbers B_2, B_4, ...
    "d": tuple(
        (-1) ** (n + 1) * b2n / math.factorial(2 * n)
        for n, b2n in enumerate(
            (1 / 6, -1 / 30, 1 / 42, -1 / 30, 5 / 66, -691 / 2730, 7 / 6)[:_N_TERMS], start=1
        )
    ),
}


class ShapeError(NeucovError, ValueError):
    """An array whose trailing dimensions are not the ones a Lie function expects."""


def _checked(x: np.ndarray, trailing: tuple[int, ...], func: str, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < len(trailing) or x.shape[x.ndim - len(trailing) :] != trailing:
        expected = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise ShapeError(f"{func}: {name} must have shape {expected}, got {x.shape}")
    return x


def _horner(t: np.ndarray, coeffs: tuple[float, ...]) -> np.ndarray:
    out = np.full_like(t, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * t + c
    return out


# Closed forms in t = theta^2 (t > 0), written through a and b, which have no cancellation.
def _a_closed(t: np.ndarray) -> np.ndarray:
    theta = np.sqrt(t)
    return np.sin(theta) / theta


def _b_closed(t: np.ndarray) -> np.ndarray:
    theta = np.sqrt(t)
    return 2.0 * (np.sin(0.5 * theta) / theta) ** 2


def _c_closed(t: np.ndarray) -> np.ndarray:
    return (1.0 - _a_closed(t)) / t


def _q2_closed(t: np.ndarray) -> np.ndarray:
    return (0.5 - _b_closed(t)) / t


def _q3_closed(t: np.ndarray) -> np.ndarray:
    return (3.0 * _c_closed(t) - _b_closed(t)) / (2.0 * t)


def _d_closed(t: np.ndarray) -> np.ndarray:
    return (1.0 - _a_closed(t) / (2.0 * _b_closed(t))) / t


_CLOSED = {
    "a": _a_closed,
    "b": _b_closed,
    "c": _c_closed,
    "q2": _q2_closed,
    "q3": _q3_closed,
    "d": _d_closed,
}


def _coefficient(name: str, t: np.ndarray) -> np.ndarray:
    """One scalar coefficient (see ``SERIES``) at t = theta^2, series or closed form."""
    small = t < SMALL_ANGLE_RAD**2
    series = _horner(np.where(small, t, 0.0), SERIES[name])
    closed = _CLOSED[name](np.where(small, 1.0, t))
    return np.where(small, series, closed)


def _mat(c: np.ndarray) -> np.ndarray:
    return c[..., None, None]


def so3_hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix of a rotation vector: (..., 3) -> (..., 3, 3), with hat(w) @ x = w x x."""
    w = _checked(w, (3,), "so3_hat", "w")
    W = np.zeros((*w.shape[:-1], 3, 3))
    W[..., 2, 1], W[..., 0, 2], W[..., 1, 0] = w[..., 0], w[..., 1], w[..., 2]
    W[..., 1, 2], W[..., 2, 0], W[..., 0, 1] = -w[..., 0], -w[..., 1], -w[..., 2]
    return W


def so3_vee(W: np.ndarray) -> np.ndarray:
    """Inverse of so3_hat: (..., 3, 3) skew matrices -> (..., 3) vectors."""
    W = _checked(W, (3, 3), "so3_vee", "W")
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues): (..., 3) radians -> (..., 3, 3)."""
    w = _checked(w, (3,), "so3_exp", "w")
    t = np.sum(w * w, axis=-1)
    W = so3_hat(w)
    return np.eye(3) + _mat(_coefficient("a", t)) * W + _mat(_coefficient("b", t)) * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix: (..., 3, 3) -> (..., 3), norm in [0, pi].

    The angle is atan2(sin, cos), exact near 0 and near pi. The axis comes from the antisymmetric
    part of R up to a right angle; past it that part shrinks with sin(theta), so the axis is taken
    from the symmetric part, (R + R^T) / 2 - cos(theta) I = (1 - cos(theta)) a a^T, with the sign
    of the antisymmetric part. At exactly pi either sign is a valid logarithm.
    """
    R = _checked(R, (3, 3), "so3_log", "R")
    v = 0.5 * so3_vee(R - np.swapaxes(R, -1, -2))  # sin(theta) * axis
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(np.linalg.norm(v, axis=-1), cos)
    near_pi = cos < 0.0

    a = _coefficient("a", theta * theta)
    w_regular = v / np.where(near_pi, 1.0, a)[..., None]

    M = 0.5 * (R + np.swapaxes(R, -1, -2)) - _mat(cos) * np.eye(3)
    i = np.argmax(np.diagonal(M, axis1=-2, axis2=-1), axis=-1)
    col = np.take_along_axis(M, i[..., None, None], axis=-1)[..., 0]
    norm = np.where(near_pi, np.linalg.norm(col, axis=-1), 1.0)
    sign = np.where(np.sum(col * v, axis=-1) < 0.0, -1.0, 1.0)
    w_pi = col * (sign * theta / norm)[..., None]
    return np.where(near_pi[..., None], w_pi, w_regular)


def so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): (..., 3) -> (..., 3, 3), exp(w + d) ~ exp(J_l(w) d) exp(w)."""
    w = _checked(w, (3,), "so3_left_jacobian", "w")
    t = np.sum(w * w, axis=-1)
    W = so3_hat(w)
    return np.eye(3) + _mat(_coefficient("b", t)) * W + _mat(_coefficient("c", t)) * (W @ W)


def so3_left_jacobian_inv(w: np.ndarray) -> np.ndarray:
    """Inverse of so3_left_jacobian in closed form: (..., 3) -> (..., 3, 3); singular at 2 pi."""
    w = _checked(w, (3,), "so3_left_jacobian_inv", "w")
    t = np.sum(w * w, axis=-1)
    W = so3_hat(w)
    return np.eye(3) - 0.5 * W + _mat(_coefficient("d", t)) * (W @ W)


def as_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform from a rotation (..., 3, 3) and a translation (..., 3): (..., 4, 4).

    Leading dimensions broadcast against each other.
    """
    R = _checked(R, (3, 3), "as_T", "R")
    t = _checked(t, (3,), "as_T", "t")
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*lead, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_hat(xi: np.ndarray) -> np.ndarray:
    """Twist matrix: xi = [u; omega] (..., 6) -> (..., 4, 4) [[omega^, u], [0, 0]]."""
    xi = _checked(xi, (6,), "se3_hat", "xi")
    X = np.zeros((*xi.shape[:-1], 4, 4))
    X[..., :3, :3] = so3_hat(xi[..., 3:])
    X[..., :3, 3] = xi[..., :3]
    return X


def se3_vee(X: np.ndarray) -> np.ndarray:
    """Inverse of se3_hat: (..., 4, 4) -> xi = [u; omega] (..., 6)."""
    X = _checked(X, (4, 4), "se3_vee", "X")
    return np.concatenate([X[..., :3, 3], so3_vee(X[..., :3, :3])], axis=-1)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Transform of a twist xi = [u; omega] (..., 6) -> T (..., 4, 4)."""
    xi = _checked(xi, (6,), "se3_exp", "xi")
    u, w = xi[..., :3], xi[..., 3:]
    t = (so3_left_jacobian(w) @ u[..., None])[..., 0]
    return as_T(so3_exp(w), t)


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist xi = [u; omega] (..., 6) of a transform T (..., 4, 4), with |omega| <= pi."""
    T = _checked(T, (4, 4), "se3_log", "T")
    w = so3_log(T[..., :3, :3])
    u = (so3_left_jacobian_inv(w) @ T[..., :3, 3:4])[..., 0]
    return np.concatenate([u, w], axis=-1)


def se3_inv(T: np.ndarray) -> np.ndarray:
    """Inverse transform in closed form: T_a_b (..., 4, 4) -> T_b_a = [[R^T, -R^T t], [0, 1]]."""
    T = _checked(T, (4, 4), "se3_inv", "T")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return as_T(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def se3_adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint of T (..., 4, 4) on [u; omega] twists: (..., 6, 6) [[R, t^ R], [0, R]].

    A covariance of a twist in frame b moves to frame a as Ad(T_a_b) Y Ad(T_a_b)^T.
    """
    T = _checked(T, (4, 4), "se3_adjoint", "T")
    R = T[..., :3, :3]
    Ad = np.zeros((*T.shape[:-2], 6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., :3, 3:] = so3_hat(T[..., :3, 3]) @ R
    return Ad


def _se3_q(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Barfoot's Q(u, omega) (eq. 7.86), the coupling block of the SE(3) left Jacobian."""
    t = np.sum(w * w, axis=-1)
    U, W = so3_hat(u), so3_hat(w)
    WU, UW = W @ U, U @ W
    WUW = WU @ W
    return (
        0.5 * U
        + _mat(_coefficient("c", t)) * (WU + UW + WUW)
        + _mat(_coefficient("q2", t)) * (W @ WU + UW @ W - 3.0 * WUW)
        + _mat(_coefficient("q3", t)) * (WUW @ W + W @ WUW)
    )


def se3_left_jacobian(xi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SE(3): xi = [u; omega] (..., 6) -> (..., 6, 6) [[J, Q], [0, J]]."""
    xi = _checked(xi, (6,), "se3_left_jacobian", "xi")
    u, w = xi[..., :3], xi[..., 3:]
    J = so3_left_jacobian(w)
    out = np.zeros((*xi.shape[:-1], 6, 6))
    out[..., :3, :3] = J
    out[..., 3:, 3:] = J
    out[..., :3, 3:] = _se3_q(u, w)
    return out


def se3_left_jacobian_inv(xi: np.ndarray) -> np.ndarray:
    """Inverse of se3_left_jacobian: (..., 6) -> (..., 6, 6) [[J^-1, -J^-1 Q J^-1], [0, J^-1]]."""
    xi = _checked(xi, (6,), "se3_left_jacobian_inv", "xi")
    u, w = xi[..., :3], xi[..., 3:]
    Ji = so3_left_jacobian_inv(w)
    out = np.zeros((*xi.shape[:-1], 6, 6))
    out[..., :3, :3] = Ji
    out[..., 3:, 3:] = Ji
    out[..., :3, 3:] = -Ji @ _se3_q(u, w) @ Ji
    return out
