"""Error-state EKF: IMU motion model between scans, ICP pose measurements at the scans.

Nominal state: R_world_body, p_world, v_world and, optionally, gyro and accelerometer biases.
Error state (in this order, pose first in the twist order [u; omega]):

    dx = [dp (world, m), dtheta (body, rad), dv (world, m/s), dbg (rad/s), dba (m/s^2)]
    R_true = R Exp(dtheta),  p_true = p + dp,  v_true = v + dv,  b_true = b + db.

Propagation over [t_k, t_{k+1}), dt = t_{k+1} - t_k, IMU record k held constant (zero-order
hold, the discretisation neucov.kalman.imu simulates with), w = gyro - bg, a = accel - ba:

    R <- R Exp(w dt)
    v <- v + (R a + g) dt
    p <- p + v dt + 1/2 (R a + g) dt^2          (g = (0, 0, -gravity), world z up)

and P <- F P F^T + G Q G^T with

    dp'     = dp + dt dv - dt^2/2 R [a]x dtheta - dt^2/2 R dba - dt^2/2 R n_a
    dtheta' = Exp(w dt)^T dtheta - J_r(w dt) dt dbg - J_r(w dt) dt n_g
    dv'     = dv - dt R [a]x dtheta - dt R dba - dt R n_a
    db'     = db + n_b,       n_b ~ N(0, walk^2 dt)

where n_g, n_a are the white noises of one gyro and accelerometer record (the per-record
standard deviations that neucov.kalman.imu.simulate_imu adds).

Measurement: an ICP pose T_meas = T_true Exp(n), n ~ N(0, Sigma), Sigma (6, 6) in the twist order
[u; omega], a right perturbation (the covariance dataset's convention, error log(T_gt^-1 T_hat)).
Innovation z = log(T^-1 T_meas) = H dx + n to first order, with

    H = [[R^T, 0, 0, ...], [0, I, 0, ...]]         (6 x dim),

since T^-1 T_true = (Exp(dtheta), R^T dp). The model is first order in the innovation (the
SE(3) Jacobians of log are taken as identity), which costs relative errors of the order of the
innovation's angle: 1e-3 for ICP-sized corrections. After the update the error is injected into
the nominal state and the covariance reset with G = blockdiag(I, I - [dtheta/2]x, I, ...).
Which covariance Sigma the filter gets (fixed, predicted, oracle) is the caller's choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from neucov.kalman.imu import gravity_world
from neucov.kalman.linear import GaussianState, kf_update
from neucov.lie import se3_inv, se3_log, so3_exp, so3_left_jacobian
from neucov.sections import _Section

P_, TH, V, BG, BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


class ImuNoise(_Section):
    """Noise model of the IMU as the filter sees it (the kalman section holds these fields:
    neucov.kalman.kalman_config.KalmanConfig is an ImuNoise).

    gyro_noise_radps : standard deviation of one gyro record's white noise, rad/s.
    accel_noise_mps2 : standard deviation of one accelerometer record's white noise, m/s^2.
    estimate_biases : whether the state carries the two biases (dim 15) or not (dim 9).
    gyro_bias_walk : gyro bias random walk, rad/s/sqrt(s) (used when estimate_biases).
    accel_bias_walk : accelerometer bias random walk, m/s^2/sqrt(s) (used when estimate_biases).
    gravity_mps2 : magnitude of gravity; the world frame has z up.
    """

    # Per-record values above a good IMU's own (the simulator's is 0.002 rad/s, 0.05 m/s^2), for
    # a 10 Hz IMU whose zero-order hold misses the motion between records. Profiles set their own
    # (the demo's were chosen on its validation sequence). A gyro model above the IMU's noise has
    # a cost when ICP's errors are correlated from scan to scan: the filter takes ICP's attitude,
    # and gravity turns its tilt into acceleration (KITTI 00, docs/kitti.md: 15 times the noise
    # makes the fixed covariance worse than ICP alone). An IMU simulated from ground truth gets
    # its own measured noise through neucov.evaluation.matched_settings.
    gyro_noise_radps: float = Field(0.01, ge=0)
    accel_noise_mps2: float = Field(0.3, ge=0)
    estimate_biases: bool = False
    gyro_bias_walk: float = Field(1e-5, ge=0)
    accel_bias_walk: float = Field(1e-4, ge=0)
    gravity_mps2: float = Field(9.80665, gt=0)

    @property
    def dim(self) -> int:
        """Dimension of the error state: 9, or 15 with biases."""
        return 15 if self.estimate_biases else 9


@dataclass(frozen=True)
class NavState:
    """Nominal navigation state.

    R_world_body : (3, 3) rotation.
    p_world : (3,) position of the body origin, metres, world frame.
    v_world : (3,) velocity, m/s, world frame.
    gyro_bias : (3,) rad/s; accel_bias : (3,) m/s^2 (zero when the filter does not estimate them).
    """

    R_world_body: np.ndarray
    p_world: np.ndarray
    v_world: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray

    @property
    def T_world_body(self) -> np.ndarray:
        """(4, 4) pose."""
        T = np.eye(4)
        T[:3, :3] = self.R_world_body
        T[:3, 3] = self.p_world
        return T


@dataclass(frozen=True)
class FilterStep:
    """State after one scan time.

    state : nominal state (posterior when a measurement was applied, otherwise the prediction).
    P : (dim, dim) error-state covariance.
    innovation : (6,) z = log(T_prior^-1 T_meas) in [u; omega], or None without a measurement.
    innovation_cov : (6, 6) S = H P_prior H^T + Sigma, or None.
    nis : z^T S^-1 z (chi-square with 6 degrees of freedom when consistent), or None.
    """

    state: NavState
    P: np.ndarray
    innovation: np.ndarray | None = None
    innovation_cov: np.ndarray | None = None
    nis: float | None = None


def _hat(w: np.ndarray) -> np.ndarray:
    # One 3-vector; neucov.lie.so3_hat is batched and costs ~100 us a call, a third of a step.
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def pose_jacobian(state: NavState, dim: int) -> np.ndarray:
    """(6, dim) H mapping the error state to the right-perturbation pose error [u; omega]."""
    H = np.zeros((6, dim))
    H[0:3, P_] = state.R_world_body.T
    H[3:6, TH] = np.eye(3)
    return H


def pose_covariance(state: NavState, P: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of xi in T_true = T Exp(xi), twist order [u; omega], body frame."""
    H = pose_jacobian(state, P.shape[0])
    C = H @ P @ H.T
    return 0.5 * (C + C.T)


def propagate(
    state: NavState,
    P: np.ndarray,
    gyro_radps: np.ndarray,
    accel_mps2: np.ndarray,
    dt: float,
    noise: ImuNoise,
) -> tuple[NavState, np.ndarray]:
    """Propagate the state and covariance over dt with one IMU record held constant.

    Parameters
    ----------
    state, P : state at t_k and its (dim, dim) error covariance.
    gyro_radps : (3,) angular rate, body frame.
    accel_mps2 : (3,) specific force, body frame (includes the gravity reaction).
    dt : seconds, > 0.
    noise : the IMU noise model (its dim must match P).

    Returns
    -------
    The state at t_k + dt and its covariance.
    """
    dim = noise.dim
    R = state.R_world_body
    w = np.asarray(gyro_radps, dtype=float) - state.gyro_bias
    a = np.asarray(accel_mps2, dtype=float) - state.accel_bias
    g = gravity_world(noise.gravity_mps2)
    acc_world = R @ a + g
    phi = w * dt
    dR = so3_exp(phi)
    J_r = so3_left_jacobian(-phi)

    F = np.eye(dim)
    Ra_x = R @ _hat(a)
    F[P_, V] = dt * np.eye(3)
    F[P_, TH] = -0.5 * dt**2 * Ra_x
    F[TH, TH] = dR.T
    F[V, TH] = -dt * Ra_x
    G = np.zeros((dim, 12 if noise.estimate_biases else 6))
    G[TH, 0:3] = -J_r * dt
    G[P_, 3:6] = -0.5 * dt**2 * R
    G[V, 3:6] = -dt * R
    q = [noise.gyro_noise_radps**2] * 3 + [noise.accel_noise_mps2**2] * 3
    if noise.estimate_biases:
        F[P_, BA] = -0.5 * dt**2 * R
        F[V, BA] = -dt * R
        F[TH, BG] = -J_r * dt
        G[BG, 6:9] = np.eye(3)
        G[BA, 9:12] = np.eye(3)
        q += [noise.gyro_bias_walk**2 * dt] * 3 + [noise.accel_bias_walk**2 * dt] * 3
    P_new = F @ P @ F.T + (G * np.asarray(q)) @ G.T

    new = NavState(
        R_world_body=R @ dR,
        p_world=state.p_world + state.v_world * dt + 0.5 * acc_world * dt**2,
        v_world=state.v_world + acc_world * dt,
        gyro_bias=state.gyro_bias,
        accel_bias=state.accel_bias,
    )
    return new, 0.5 * (P_new + P_new.T)


def inject(state: NavState, dx: np.ndarray) -> NavState:
    """Add an error-state correction dx (dim,) to the nominal state."""
    dim = dx.size
    return NavState(
        R_world_body=state.R_world_body @ so3_exp(dx[TH]),
        p_world=state.p_world + dx[P_],
        v_world=state.v_world + dx[V],
        gyro_bias=state.gyro_bias + (dx[BG] if dim == 15 else 0.0),
        accel_bias=state.accel_bias + (dx[BA] if dim == 15 else 0.0),
    )


def update_pose(
    state: NavState, P: np.ndarray, T_meas: np.ndarray, Sigma: np.ndarray
) -> FilterStep:
    """Apply one ICP pose measurement T_meas = T_true Exp(n), n ~ N(0, Sigma).

    Parameters
    ----------
    state, P : prior state and (dim, dim) error covariance.
    T_meas : (4, 4) measured T_world_body.
    Sigma : (6, 6) measurement covariance, twist order [u; omega], right perturbation.

    Returns
    -------
    FilterStep with the posterior, the innovation, its covariance and the NIS.
    """
    dim = P.shape[0]
    z = se3_log(se3_inv(state.T_world_body) @ T_meas)
    H = pose_jacobian(state, dim)
    upd = kf_update(GaussianState(np.zeros(dim), P), H, Sigma, z)
    dx = upd.state.x
    posterior = inject(state, dx)
    # Reset: the rotation error is now relative to the corrected rotation.
    Gr = np.eye(dim)
    Gr[TH, TH] = np.eye(3) - _hat(0.5 * dx[TH])
    P_post = Gr @ upd.state.P @ Gr.T
    return FilterStep(posterior, 0.5 * (P_post + P_post.T), z, upd.innovation_cov, upd.nis)
