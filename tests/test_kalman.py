"""The error-state EKF: IMU propagation, pose updates and the covariance strategies end to end.

Ground truth here is built with scipy's Rotation (independent of neucov.lie) from a smooth,
car-like analytic trajectory, or read from the real KITTI sequence 00 poses.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from neucov.errors import DataError
from neucov.kalman import (
    ImuNoise,
    NavState,
    ade,
    fde,
    icp_only,
    nees,
    nees_summary,
    pose_covariance,
    pose_error,
    propagate,
    run_filter,
    simulate_imu,
    update_pose,
    velocities_from_poses,
)
from neucov.lie import se3_exp, so3_log


def car_trajectory(F: int, dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(F,) times and (F, 4, 4) T_world_body of a car at ~10 m/s, weaving, with roll and pitch."""
    t = np.arange(F) * dt
    x = 10 * t + 2 * np.sin(0.3 * t)
    y = 20 * np.sin(0.1 * t)
    z = 0.5 * np.sin(0.2 * t)
    yaw = np.arctan2(2 * np.cos(0.1 * t), 10 + 0.6 * np.cos(0.3 * t))
    euler = np.c_[yaw, 0.02 * np.sin(0.5 * t), 0.03 * np.sin(0.7 * t)]
    T = np.tile(np.eye(4), (F, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("ZYX", euler).as_matrix()
    T[:, :3, 3] = np.c_[x, y, z]
    return t, T


# simulate_imu's gravity (9.81): the filter must assume the same one.
G_SIM = 9.81
SMALL_NOISE = ImuNoise(gyro_noise_radps=1e-3, accel_noise_mps2=1e-2, gravity_mps2=G_SIM)


def no_measurements(F: int) -> tuple[np.ndarray, list[None]]:
    return np.tile(np.eye(4), (F, 1, 1)), [None] * F


def test_simulated_imu_at_rest_reads_gravity_reaction():
    t = np.arange(5) * 0.1
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # body y points up
    imu = simulate_imu(T, t)
    np.testing.assert_allclose(
        imu.accel_mps2, np.tile([0, 0, 0], (5, 1)) + [0, 9.81, 0], atol=1e-12
    )
    np.testing.assert_allclose(imu.gyro_radps, 0, atol=1e-15)
    assert imu.source == "simulated"


def test_noise_free_propagation_reproduces_a_smooth_trajectory():
    t, T = car_trajectory(600)  # 60 s, ~600 m
    imu = simulate_imu(T, t)
    v = velocities_from_poses(T, t)
    traj = run_filter(T[0], v[0], 1e-6 * np.eye(9), imu, *no_measurements(len(t)), SMALL_NOISE)
    err = pose_error(traj.poses, T)
    drift = np.linalg.norm(traj.positions - T[:, :3, 3], axis=1)
    assert np.abs(err[:, 3:]).max() < 1e-12
    np.testing.assert_allclose(traj.velocities, v, atol=1e-9)
    # Measured: 0.68 mm at most over the 60 s; the trapezoid error telescopes (imu docstring).
    assert drift.max() < 2e-3
    assert not traj.updated.any() and np.isnan(traj.nis).all()


@pytest.mark.kitti
def test_noise_free_propagation_on_real_kitti_poses_stays_within_the_telescoping_bound(
    kitti_root,
):
    kitti = kitti_root
    F = 500
    T_cam = np.tile(np.eye(4), (F, 1, 1))
    T_cam[:, :3, :] = np.loadtxt(kitti / "poses" / "00.txt", max_rows=F).reshape(F, 3, 4)
    line = next(
        ln for ln in (kitti / "sequences/00/calib.txt").read_text().splitlines() if ln[:3] == "Tr:"
    )
    Tr = np.eye(4)
    Tr[:3, :] = np.array(line.split()[1:], dtype=float).reshape(3, 4)
    T = np.linalg.inv(Tr) @ T_cam @ Tr
    # The poses file keeps 12 digits, so its rotations are orthonormal only to ~1e-10; project.
    U, _, Vt = np.linalg.svd(T[:, :3, :3])
    T[:, :3, :3] = U @ Vt
    dt = np.mean(np.diff(np.loadtxt(kitti / "sequences/00/times.txt")))
    t = np.arange(F) * dt
    imu = simulate_imu(T, t)
    traj = run_filter(T[0], velocities_from_poses(T, t)[0], 1e-6 * np.eye(9), imu,
                      *no_measurements(F), SMALL_NOISE)  # fmt: skip

    p = T[:, :3, 3]
    drift = np.linalg.norm(traj.positions - p, axis=1)
    # For uniform dt the position error after k steps is (D2_k - D2_1) / 4, D2_k the second
    # difference of positions at k, so it cannot accumulate over the 360 m.
    d2 = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1)
    bound = (np.r_[d2[0], d2, d2[-1]] + d2[0]) / 4
    assert np.all(drift <= bound + 1e-6)
    assert np.abs(pose_error(traj.poses, T)[:, 3:]).max() < 1e-10
    assert 0.005 < drift.max() < 0.05  # measured 0.027 m: real driving has sharp accelerations


@pytest.mark.parametrize("estimate_biases", [False, True])
def test_propagated_covariance_matches_monte_carlo_errors(estimate_biases):
    # Sample initial errors from P0 and IMU noise from the noise model, propagate the nominal
    # state, and check the errors against the filter's covariance by their NEES.
    rng = np.random.default_rng(11)
    t, T = car_trajectory(21)
    noise = ImuNoise(gyro_noise_radps=5e-3, accel_noise_mps2=0.3, gyro_bias_walk=1e-3,
                     accel_bias_walk=1e-2, estimate_biases=estimate_biases,
                     gravity_mps2=G_SIM)  # fmt: skip
    dim = noise.dim
    sig0 = (
        [0.05] * 3 + [0.01] * 3 + [0.1] * 3 + ([2e-3] * 3 + [0.05] * 3 if estimate_biases else [])
    )
    P0 = np.diag(np.square(sig0))
    v = velocities_from_poses(T, t)
    clean = simulate_imu(T, t)
    truth0 = NavState(T[0, :3, :3], T[0, :3, 3], v[0], np.zeros(3), np.zeros(3))

    n_runs = 60
    errors = []
    P = None
    for _ in range(n_runs):
        dx = np.sqrt(np.diag(P0)) * rng.standard_normal(dim)
        b_g, b_a = (dx[9:12], dx[12:15]) if estimate_biases else (np.zeros(3), np.zeros(3))
        true = NavState(truth0.R_world_body, truth0.p_world, truth0.v_world, b_g, b_a)
        est = NavState(
            true.R_world_body @ Rotation.from_rotvec(-dx[3:6]).as_matrix(),
            true.p_world - dx[0:3],
            true.v_world - dx[6:9],
            np.zeros(3),
            np.zeros(3),
        )
        P_run = P0
        for k in range(len(t) - 1):
            dt = t[k + 1] - t[k]
            n_g = noise.gyro_noise_radps * rng.standard_normal(3)
            n_a = noise.accel_noise_mps2 * rng.standard_normal(3)
            gyro = clean.gyro_radps[k] + true.gyro_bias
            accel = clean.accel_mps2[k] + true.accel_bias
            est, P_run = propagate(est, P_run, gyro + n_g, accel + n_a, dt, noise)
            true, _ = propagate(true, P0, gyro, accel, dt, noise)
            if estimate_biases:  # the bias random walk the model assumes
                true = NavState(
                    true.R_world_body,
                    true.p_world,
                    true.v_world,
                    true.gyro_bias + noise.gyro_bias_walk * np.sqrt(dt) * rng.standard_normal(3),
                    true.accel_bias + noise.accel_bias_walk * np.sqrt(dt) * rng.standard_normal(3),
                )
        err = np.concatenate(
            [
                true.p_world - est.p_world,
                so3_log(est.R_world_body.T @ true.R_world_body),
                true.v_world - est.v_world,
            ]
            + (
                [true.gyro_bias - est.gyro_bias, true.accel_bias - est.accel_bias]
                if estimate_biases
                else []
            )
        )
        errors.append(err)
        P = P_run if P is None else P
    errors = np.array(errors)
    s = nees_summary(nees(errors, np.broadcast_to(P, (n_runs, dim, dim))), dim)
    # The runs are independent, so the chi-square bounds on the average hold exactly.
    assert s.consistent, s
    # The test has teeth: about half the velocity variance comes from the attitude error tilting
    # gravity (0.01 rad * 9.81 m/s^2 * 2 s), which a dropped F[v, theta] term would lose.
    var_v_without_tilt = 3 * (0.1**2 + 20 * (noise.accel_noise_mps2 * 0.1) ** 2)
    assert np.trace(P[6:9, 6:9]) > 1.5 * var_v_without_tilt


def test_a_precise_measurement_pins_the_pose_and_a_vague_prior_takes_its_covariance():
    rng = np.random.default_rng(5)
    R = Rotation.random(random_state=2).as_matrix()
    state = NavState(R, np.array([1.0, 2.0, 3.0]), np.zeros(3), np.zeros(3), np.zeros(3))
    A = rng.normal(size=(6, 6))
    Sigma = 1e-4 * (A @ A.T + 0.1 * np.eye(6))
    # The update is first order in the innovation (~1e-3 here); a wrong frame in H would be O(1).
    T_meas = state.T_world_body @ se3_exp(np.array([0.01, -0.005, 0.008, 1e-3, -5e-4, 8e-4]))

    # Prior 1e6 times vaguer than the measurement: the posterior pose covariance (right
    # perturbation, body frame) is the measurement's, in whitened terms.
    step = update_pose(state, 1e2 * np.eye(9), T_meas, Sigma)
    L_inv = np.linalg.inv(np.linalg.cholesky(Sigma))
    C = L_inv @ pose_covariance(step.state, step.P) @ L_inv.T
    np.testing.assert_allclose(C, np.eye(6), atol=1e-2)
    # Measurement 1e8 times sharper than the prior: the posterior is the measured pose.
    step = update_pose(state, 1e-2 * np.eye(9), T_meas, 1e-10 * np.eye(6))
    np.testing.assert_allclose(step.state.T_world_body, T_meas, atol=1e-6)
    assert step.innovation is not None and step.nis > 0


def scenario(F: int = 300):
    """Measurement covariances that vary strongly and anisotropically over time."""
    t, T = car_trajectory(F)
    base = np.diag(np.square([0.05, 0.05, 0.03, 0.002, 0.002, 0.004]))
    Sig = np.tile(base, (F, 1, 1))
    Sig[60:150, 0, 0] *= 100  # a corridor: forward 10x worse in standard deviation
    Sig[150:180, 1, 1] *= 100  # then sideways
    Sig[200:250] *= 0.1  # a well-structured stretch
    return t, T, Sig


def simulate_run(t, T, Sig, noise, P0, seed):
    rng = np.random.default_rng(seed)
    imu = simulate_imu(T, t, noise.accel_noise_mps2, noise.gyro_noise_radps, seed=seed + 1000)
    n = np.einsum("fij,fj->fi", np.linalg.cholesky(Sig), rng.standard_normal((len(t), 6)))
    meas = T @ se3_exp(n)  # T_meas = T_gt Exp(n), n ~ N(0, Sigma_k)
    x0 = np.sqrt(np.diag(P0)) * rng.standard_normal(P0.shape[0])
    T0 = T[0] @ se3_exp(np.r_[T[0, :3, :3].T @ x0[:3], x0[3:6]])
    v0 = velocities_from_poses(T, t)[0] + x0[6:9]
    return imu, meas, T0, v0


def test_true_covariances_beat_their_mean_and_are_consistent():
    t, T, Sig = scenario()
    F = len(t)
    noise = ImuNoise(gyro_noise_radps=1e-3, accel_noise_mps2=0.05, gravity_mps2=G_SIM)
    P0 = np.diag(np.square([0.05] * 3 + [0.002] * 3 + [0.1] * 3))
    Sig_fixed = np.broadcast_to(Sig.mean(axis=0), (F, 6, 6))
    gt = T[:, :3, 3]
    results = {"icp": [], "fixed": [], "true": []}
    run_nees, nis_all = [], []
    for seed in range(20):
        imu, meas, T0, v0 = simulate_run(t, T, Sig, noise, P0, seed)
        true = run_filter(T0, v0, P0, imu, meas, Sig, noise)
        run_nees.append(nees(pose_error(true.poses, T), true.pose_covariances))
        nis_all.append(true.nis)
        if seed >= 8:
            continue
        icp = icp_only(t, meas, Sig)
        fixed = run_filter(T0, v0, P0, imu, meas, Sig_fixed, noise)
        for name, traj in (("icp", icp), ("fixed", fixed), ("true", true)):
            results[name].append((ade(traj.positions, gt), fde(traj.positions, gt)))
        if seed == 0:
            over = run_filter(T0, v0, P0, imu, meas, 0.1 * Sig, noise)
            under = run_filter(T0, v0, P0, imu, meas, 10 * Sig, noise)
            over_nees = nees(pose_error(over.poses, T), over.pose_covariances)
            under_nees = nees(pose_error(under.poses, T), under.pose_covariances)
    m = {k: np.mean(v, axis=0) for k, v in results.items()}
    # Measured mean ADE over the 8 runs: ICP 0.193 m, fixed 0.062 m, true 0.036 m.
    assert m["true"][0] < 0.8 * m["fixed"][0] < 0.8 * m["icp"][0]
    assert all(
        a_t < a_f for (a_t, _), (a_f, _) in zip(results["true"], results["fixed"], strict=True)
    )

    # Filter errors are correlated in time, so one run's average NEES scatters far more than the
    # chi-square bounds for F independent steps allow (std 0.74 over 40 runs, against 0.2 for
    # independent steps; mean 6.10 +- 0.12). The average over 20 independent runs (std ~0.17)
    # falls within one run's bounds (6 -0.39/+0.40).
    one_run = nees_summary(run_nees[0], 6)
    assert one_run.lower <= np.mean(run_nees) <= one_run.upper
    # Innovations of a consistent filter are white, so the pooled NIS meets exact bounds.
    nis = nees_summary(np.concatenate(nis_all), 6)
    assert nis.consistent, nis
    assert abs(nis.fraction_inside - 0.95) < 0.02
    assert nees_summary(over_nees, 6).overconfident  # measured 46
    assert nees_summary(under_nees, 6).mean_nees < one_run.lower  # measured 2.8


def test_biases_are_estimated_when_the_state_carries_them():
    t, T, Sig = scenario()
    b_g, b_a = np.array([2e-3, -1e-3, 3e-3]), np.array([0.08, -0.05, 0.06])
    noise = ImuNoise(
        gyro_noise_radps=1e-3, accel_noise_mps2=0.05, estimate_biases=True, gravity_mps2=G_SIM
    )
    imu = simulate_imu(T, t, 0.05, 1e-3, accel_bias=b_a, gyro_bias=b_g, seed=4)
    rng = np.random.default_rng(4)
    meas = T @ se3_exp(
        np.einsum("fij,fj->fi", np.linalg.cholesky(Sig), rng.standard_normal((len(t), 6)))
    )
    v0 = velocities_from_poses(T, t)[0]
    P0 = np.diag(np.square([0.05] * 3 + [0.002] * 3 + [0.1] * 3 + [5e-3] * 3 + [0.2] * 3))
    with_b = run_filter(T[0], v0, P0, imu, meas, Sig, noise)
    no_biases = noise.model_copy(update={"estimate_biases": False})
    without = run_filter(T[0], v0, P0[:9, :9], imu, meas, Sig, no_biases)
    est_err = with_b.biases[-1] - np.r_[b_g, b_a]
    sd = np.sqrt(np.diag(with_b.covariances[-1])[9:15])
    assert np.all(np.abs(est_err) < 4 * sd), (est_err, sd)
    assert np.all(sd < 0.5 * np.abs(np.r_[b_g, b_a]))  # the data did inform every bias
    gt = T[:, :3, 3]
    assert ade(with_b.positions, gt) < ade(without.positions, gt)


def test_bad_inputs_name_the_frame():
    t, T = car_trajectory(10)
    imu = simulate_imu(T, t)
    v0 = velocities_from_poses(T, t)[0]
    Sig = np.tile(1e-4 * np.eye(6), (10, 1, 1))
    Sig[7, 2, 2] = -1.0
    with pytest.raises(DataError, match="frame 7.*positive definite"):
        run_filter(T[0], v0, 1e-4 * np.eye(9), imu, T, Sig)
    t_bad = t.copy()
    t_bad[4] = t_bad[3]
    with pytest.raises(DataError, match="frame 4"):
        simulate_imu(T, t_bad)
    with pytest.raises(ValueError, match="measurements"):
        run_filter(T[0], v0, 1e-4 * np.eye(9), imu, T[:5], Sig[:5])
