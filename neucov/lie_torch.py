"""SO(3) and SE(3) in torch: the functions of ``neucov.lie``, same names, same maths, on tensors.

Twist order and formulas are those of ``neucov.lie`` (xi = [u; omega], translation first). Every
function is batched over leading dimensions, keeps the input's floating dtype and device (CUDA
included, no numpy round trip) and is differentiable: nothing is written in place, and each
branch (series or closed form, near pi or not) is evaluated on inputs that are safe for it, so
gradients are finite at zero angle. Non-floating inputs are converted to float64.
"""

from __future__ import annotations

import torch

from neucov.lie import SERIES, SMALL_ANGLE_RAD, ShapeError

__all__ = [
    "SMALL_ANGLE_RAD",
    "ShapeError",
    "as_T",
    "se3_adjoint",
    "se3_exp",
    "se3_hat",
    "se3_inv",
    "se3_left_jacobian",
    "se3_left_jacobian_inv",
    "se3_log",
    "se3_vee",
    "so3_exp",
    "so3_hat",
    "so3_left_jacobian",
    "so3_left_jacobian_inv",
    "so3_log",
    "so3_vee",
]


def _checked(x: torch.Tensor, trailing: tuple[int, ...], func: str, name: str) -> torch.Tensor:
    x = torch.as_tensor(x)
    if not x.is_floating_point():
        x = x.to(torch.float64)
    if x.ndim < len(trailing) or tuple(x.shape[x.ndim - len(trailing) :]) != trailing:
        expected = "(..., " + ", ".join(map(str, trailing)) + ")"
        raise ShapeError(f"{func}: {name} must have shape {expected}, got {tuple(x.shape)}")
    return x


def _horner(t: torch.Tensor, coeffs: tuple[float, ...]) -> torch.Tensor:
    out = torch.full_like(t, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * t + c
    return out


def _a_closed(t: torch.Tensor) -> torch.Tensor:
    theta = torch.sqrt(t)
    return torch.sin(theta) / theta


def _b_closed(t: torch.Tensor) -> torch.Tensor:
    theta = torch.sqrt(t)
    return 2.0 * (torch.sin(0.5 * theta) / theta) ** 2


def _c_closed(t: torch.Tensor) -> torch.Tensor:
    return (1.0 - _a_closed(t)) / t


def _q2_closed(t: torch.Tensor) -> torch.Tensor:
    return (0.5 - _b_closed(t)) / t


def _q3_closed(t: torch.Tensor) -> torch.Tensor:
    return (3.0 * _c_closed(t) - _b_closed(t)) / (2.0 * t)


def _d_closed(t: torch.Tensor) -> torch.Tensor:
    return (1.0 - _a_closed(t) / (2.0 * _b_closed(t))) / t


_CLOSED = {
    "a": _a_closed,
    "b": _b_closed,
    "c": _c_closed,
    "q2": _q2_closed,
    "q3": _q3_closed,
    "d": _d_closed,
}


def _coefficient(name: str, t: torch.Tensor) -> torch.Tensor:
    """One scalar coefficient (see ``neucov.lie.SERIES``) at t = theta^2."""
    small = t < SMALL_ANGLE_RAD**2
    # Each branch sees only values it is defined for: the unused one cannot put NaN in a gradient.
    series = _horner(torch.where(small, t, 0.0), SERIES[name])
    closed = _CLOSED[name](torch.where(small, 1.0, t))
    return torch.where(small, series, closed)


def _mat(c: torch.Tensor) -> torch.Tensor:
    return c[..., None, None]


def _eye(n: int, like: torch.Tensor) -> torch.Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


def _blocks(A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    """[[A, B], [C, D]] over the last two dimensions."""
    return torch.cat([torch.cat([A, B], dim=-1), torch.cat([C, D], dim=-1)], dim=-2)


def so3_hat(w: torch.Tensor) -> torch.Tensor:
    """Skew matrix of a rotation vector: (..., 3) -> (..., 3, 3), with hat(w) @ x = w x x."""
    w = _checked(w, (3,), "so3_hat", "w")
    x, y, z = w.unbind(-1)
    zero = torch.zeros_like(x)
    rows = [torch.stack(r, dim=-1) for r in ((zero, -z, y), (z, zero, -x), (-y, x, zero))]
    return torch.stack(rows, dim=-2)


def so3_vee(W: torch.Tensor) -> torch.Tensor:
    """Inverse of so3_hat: (..., 3, 3) skew matrices -> (..., 3) vectors."""
    W = _checked(W, (3, 3), "so3_vee", "W")
    return torch.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], dim=-1)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of a rotation vector (Rodrigues): (..., 3) radians -> (..., 3, 3)."""
    w = _checked(w, (3,), "so3_exp", "w")
    t = (w * w).sum(-1)
    W = so3_hat(w)
    return _eye(3, w) + _mat(_coefficient("a", t)) * W + _mat(_coefficient("b", t)) * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector of a rotation matrix: (..., 3, 3) -> (..., 3), norm in [0, pi].

    Same method as ``neucov.lie.so3_log``: angle from atan2, axis from the antisymmetric part up
    to a right angle and from the symmetric part past it.
    """
    R = _checked(R, (3, 3), "so3_log", "R")
    Rt = R.transpose(-1, -2)
    v = 0.5 * so3_vee(R - Rt)  # sin(theta) * axis
    cos = 0.5 * (torch.diagonal(R, dim1=-2, dim2=-1).sum(-1) - 1.0)
    s2 = (v * v).sum(-1)
    # sqrt has an infinite derivative at 0: take it only where sin(theta) > 0.
    sin = torch.where(s2 > 0.0, torch.sqrt(torch.where(s2 > 0.0, s2, 1.0)), 0.0)
    theta = torch.atan2(sin, cos)
    near_pi = cos < 0.0

    a = _coefficient("a", theta * theta)
    w_regular = v / torch.where(near_pi, 1.0, a)[..., None]

    M = 0.5 * (R + Rt) - _mat(cos) * _eye(3, R)
    i = torch.argmax(torch.diagonal(M, dim1=-2, dim2=-1), dim=-1)
    col = torch.take_along_dim(M, i[..., None, None], dim=-1)[..., 0]
    norm = torch.sqrt(torch.where(near_pi, (col * col).sum(-1), 1.0))
    sign = torch.where((col * v).sum(-1) < 0.0, -1.0, 1.0).to(R.dtype)
    w_pi = col * (sign * theta / norm)[..., None]
    return torch.where(near_pi[..., None], w_pi, w_regular)


def so3_left_jacobian(w: torch.Tensor) -> torch.Tensor:
    """Left Jacobian of SO(3): (..., 3) -> (..., 3, 3), exp(w + d) ~ exp(J_l(w) d) exp(w)."""
    w = _checked(w, (3,), "so3_left_jacobian", "w")
    t = (w * w).sum(-1)
    W = so3_hat(w)
    return _eye(3, w) + _mat(_coefficient("b", t)) * W + _mat(_coefficient("c", t)) * (W @ W)


def so3_left_jacobian_inv(w: torch.Tensor) -> torch.Tensor:
    """Inverse of so3_left_jacobian in closed form: (..., 3) -> (..., 3, 3); singular at 2 pi."""
    w = _checked(w, (3,), "so3_left_jacobian_inv", "w")
    t = (w * w).sum(-1)
    W = so3_hat(w)
    return _eye(3, w) - 0.5 * W + _mat(_coefficient("d", t)) * (W @ W)


def as_T(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Homogeneous transform from a rotation (..., 3, 3) and a translation (..., 3): (..., 4, 4).

    Leading dimensions broadcast against each other.
    """
    R = _checked(R, (3, 3), "as_T", "R")
    t = _checked(t, (3,), "as_T", "t")
    lead = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    R = R.expand(*lead, 3, 3)
    t = t.expand(*lead, 3)
    bottom = torch.zeros((*lead, 1, 4), dtype=R.dtype, device=R.device)
    bottom = bottom + torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=R.dtype, device=R.device)
    return torch.cat([torch.cat([R, t[..., None]], dim=-1), bottom], dim=-2)


def se3_hat(xi: torch.Tensor) -> torch.Tensor:
    """Twist matrix: xi = [u; omega] (..., 6) -> (..., 4, 4) [[omega^, u], [0, 0]]."""
    xi = _checked(xi, (6,), "se3_hat", "xi")
    top = torch.cat([so3_hat(xi[..., 3:]), xi[..., :3, None]], dim=-1)
    return torch.cat([top, torch.zeros_like(top[..., :1, :])], dim=-2)


def se3_vee(X: torch.Tensor) -> torch.Tensor:
    """Inverse of se3_hat: (..., 4, 4) -> xi = [u; omega] (..., 6)."""
    X = _checked(X, (4, 4), "se3_vee", "X")
    return torch.cat([X[..., :3, 3], so3_vee(X[..., :3, :3])], dim=-1)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Transform of a twist xi = [u; omega] (..., 6) -> T (..., 4, 4)."""
    xi = _checked(xi, (6,), "se3_exp", "xi")
    u, w = xi[..., :3], xi[..., 3:]
    t = (so3_left_jacobian(w) @ u[..., None])[..., 0]
    return as_T(so3_exp(w), t)


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Twist xi = [u; omega] (..., 6) of a transform T (..., 4, 4), with |omega| <= pi."""
    T = _checked(T, (4, 4), "se3_log", "T")
    w = so3_log(T[..., :3, :3])
    u = (so3_left_jacobian_inv(w) @ T[..., :3, 3:4])[..., 0]
    return torch.cat([u, w], dim=-1)


def se3_inv(T: torch.Tensor) -> torch.Tensor:
    """Inverse transform in closed form: T_a_b (..., 4, 4) -> T_b_a = [[R^T, -R^T t], [0, 1]]."""
    T = _checked(T, (4, 4), "se3_inv", "T")
    Rt = T[..., :3, :3].transpose(-1, -2)
    return as_T(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def se3_adjoint(T: torch.Tensor) -> torch.Tensor:
    """Adjoint of T (..., 4, 4) on [u; omega] twists: (..., 6, 6) [[R, t^ R], [0, R]]."""
    T = _checked(T, (4, 4), "se3_adjoint", "T")
    R = T[..., :3, :3]
    return _blocks(R, so3_hat(T[..., :3, 3]) @ R, torch.zeros_like(R), R)


def _se3_q(u: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Barfoot's Q(u, omega) (eq. 7.86), the coupling block of the SE(3) left Jacobian."""
    t = (w * w).sum(-1)
    U, W = so3_hat(u), so3_hat(w)
    WU, UW = W @ U, U @ W
    WUW = WU @ W
    return (
        0.5 * U
        + _mat(_coefficient("c", t)) * (WU + UW + WUW)
        + _mat(_coefficient("q2", t)) * (W @ WU + UW @ W - 3.0 * WUW)
        + _mat(_coefficient("q3", t)) * (WUW @ W + W @ WUW)
    )


def se3_left_jacobian(xi: torch.Tensor) -> torch.Tensor:
    """Left Jacobian of SE(3): xi = [u; omega] (..., 6) -> (..., 6, 6) [[J, Q], [0, J]]."""
    xi = _checked(xi, (6,), "se3_left_jacobian", "xi")
    u, w = xi[..., :3], xi[..., 3:]
    J = so3_left_jacobian(w)
    return _blocks(J, _se3_q(u, w), torch.zeros_like(J), J)


def se3_left_jacobian_inv(xi: torch.Tensor) -> torch.Tensor:
    """Inverse of se3_left_jacobian: (..., 6) -> (..., 6, 6) [[J^-1, -J^-1 Q J^-1], [0, J^-1]]."""
    xi = _checked(xi, (6,), "se3_left_jacobian_inv", "xi")
    u, w = xi[..., :3], xi[..., 3:]
    Ji = so3_left_jacobian_inv(w)
    return _blocks(Ji, -Ji @ _se3_q(u, w) @ Ji, torch.zeros_like(Ji), Ji)
