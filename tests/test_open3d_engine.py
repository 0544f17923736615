"""Open3dEngine: recovers a known transform, equals a manual registration_icp call, counts
iterations that agree with re-running Open3D under a lower iteration limit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from neucov.datasets import KittiOdometryReader
from neucov.generation.localmap import (
    LocalMapConfig,
    build_local_map,
    local_map_frames,
    voxel_down_sample,
)
from neucov.icp.engine import IcpConfig, IcpProblem
from neucov.icp.open3d_engine import Open3dEngine, set_open3d_threads, set_single_thread
from neucov.lie import se3_exp, se3_inv, se3_log

LO = np.array([-8.0, -5.0, -1.5])
HI = np.array([12.0, 7.0, 3.5])


def room(
    spacing_m: float | None, n_points: int | None = None, seed: int = 0, margin_m: float = 0.0
):
    """Points and inward normals on the six faces of a box around the origin.

    spacing_m gives a regular grid (the map); n_points gives uniform random points (the scan).
    """
    rng = np.random.default_rng(seed)
    area = [np.prod(np.delete(HI - LO, axis)) for axis in range(3)]
    points, normals = [], []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        for side, sign in ((LO[axis], 1.0), (HI[axis], -1.0)):
            if spacing_m is not None:
                ga = np.arange(LO[a] + margin_m, HI[a] - margin_m + 1e-9, spacing_m)
                gb = np.arange(LO[b] + margin_m, HI[b] - margin_m + 1e-9, spacing_m)
                A, B = np.meshgrid(ga, gb, indexing="ij")
                A, B = A.ravel(), B.ravel()
            else:
                k = int(round(n_points * area[axis] / (2 * sum(area))))
                A = rng.uniform(LO[a] + margin_m, HI[a] - margin_m, k)
                B = rng.uniform(LO[b] + margin_m, HI[b] - margin_m, k)
            P = np.empty((len(A), 3))
            P[:, axis], P[:, a], P[:, b] = side, A, B
            N = np.zeros_like(P)
            N[:, axis] = sign
            points.append(P)
            normals.append(N)
    return np.concatenate(points), np.concatenate(normals)


def room_problem(T_map_scan: np.ndarray, noise_m: float = 0.0, seed: int = 0) -> IcpProblem:
    map_points, map_normals = room(0.25)
    scan_map, _ = room(None, n_points=3000, seed=seed, margin_m=0.5)
    scan_map = scan_map + noise_m * np.random.default_rng(seed + 1).standard_normal(scan_map.shape)
    T_scan_map = se3_inv(T_map_scan)
    scan = scan_map @ T_scan_map[:3, :3].T + T_scan_map[:3, 3]
    return IcpProblem(scan_points=scan, map_points=map_points, map_normals=map_normals)


def errors_mm_deg(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    xi = se3_log(se3_inv(T_a) @ T_b)
    return 1e3 * float(np.linalg.norm(xi[:3])), float(np.rad2deg(np.linalg.norm(xi[3:])))


T_TRUE = se3_exp(np.array([0.3, -0.2, 0.1, np.deg2rad(2.0), np.deg2rad(-1.0), np.deg2rad(3.0)]))


def test_recovers_a_known_transform():
    problem = room_problem(T_TRUE)
    engine = Open3dEngine(IcpConfig(max_correspondence_m=2.0, max_iterations=50))
    result = engine.register(problem, np.eye(4)[None])
    dt_mm, dr_deg = errors_mm_deg(T_TRUE, result.T_map_scan[0])
    assert dt_mm < 1.0 and dr_deg < 0.01, (dt_mm, dr_deg)
    assert result.fitness[0] == pytest.approx(1.0)
    assert result.inlier_rmse[0] < 0.25  # point-to-point, map grid spacing 0.25 m
    assert 1 <= result.iterations[0] < 50


def test_equals_manual_registration_icp_calls():
    problem = room_problem(T_TRUE)
    params = IcpConfig(max_correspondence_m=1.0, max_iterations=30)
    rng = np.random.default_rng(5)
    T_init = se3_exp(rng.normal(0.0, [0.2, 0.2, 0.2, 0.03, 0.03, 0.03], size=(4, 6))) @ T_TRUE
    result = Open3dEngine(params).register(problem, T_init)

    reg = o3d.pipelines.registration
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(problem.scan_points))
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(problem.map_points))
    target.normals = o3d.utility.Vector3dVector(problem.map_normals)
    for i, T0 in enumerate(T_init):
        manual = reg.registration_icp(
            source,
            target,
            1.0,
            T0,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(1e-6, 1e-6, 30),
        )
        np.testing.assert_allclose(result.T_map_scan[i], manual.transformation, atol=1e-12)
        assert result.fitness[i] == pytest.approx(manual.fitness, abs=1e-12)
        assert result.inlier_rmse[i] == pytest.approx(manual.inlier_rmse, abs=1e-12)


def test_iteration_count_agrees_with_lower_iteration_limits():
    # If the count k is right, Open3D with max_iteration = k gives the same pose as the full run
    # and max_iteration = k - 1 a different one.
    problem = room_problem(T_TRUE)
    T_init = se3_exp(np.array([0.5, 0.4, -0.2, 0.05, -0.04, 0.06]))[None] @ T_TRUE
    full = Open3dEngine(IcpConfig(max_iterations=60, relative_fitness=1e-9, relative_rmse=1e-9))
    r = full.register(problem, T_init)
    k = int(r.iterations[0])
    assert 2 <= k < 60
    at_k = Open3dEngine(IcpConfig(max_iterations=k, relative_fitness=1e-9, relative_rmse=1e-9))
    before = Open3dEngine(
        IcpConfig(max_iterations=k - 1, relative_fitness=1e-9, relative_rmse=1e-9)
    )
    r_k = at_k.register(problem, T_init)
    r_before = before.register(problem, T_init)
    np.testing.assert_allclose(r_k.T_map_scan, r.T_map_scan, atol=1e-12)
    assert r_k.iterations[0] == k and r_before.iterations[0] == k - 1
    assert np.max(np.abs(r_before.T_map_scan - r.T_map_scan)) > 1e-12
    # Without counting the result is the same and the count is reported as -1.
    quiet = Open3dEngine(
        IcpConfig(max_iterations=60, relative_fitness=1e-9, relative_rmse=1e-9),
        count_iterations=False,
    ).register(problem, T_init)
    np.testing.assert_allclose(quiet.T_map_scan, r.T_map_scan, atol=1e-12)
    assert quiet.iterations[0] == -1


def test_thread_limit_applies_to_open3d():
    previous = set_single_thread()
    try:
        assert o3d.utility.get_max_threads() == 1
        assert set_open3d_threads(2) == 1 and o3d.utility.get_max_threads() == 2
    finally:
        o3d.utility.set_max_threads(0)
    assert previous >= 1
    with pytest.raises(ValueError, match="n_threads"):
        set_open3d_threads(-1)


def test_bad_pose_shape_raises():
    with pytest.raises(ValueError, match=r"\(n, 4, 4\)"):
        Open3dEngine(IcpConfig()).register(room_problem(np.eye(4)), np.eye(4))


@pytest.mark.kitti
def test_real_kitti_scan_converges_near_ground_truth(kitti_root: Path):
    reader = KittiOdometryReader(kitti_root, "00")
    k = 25
    frames = local_map_frames(k, range(41), 20, 10, "skip")
    local = build_local_map(
        k,
        {j: reader.scan(j).points_velo for j in frames},
        {j: reader.pose(j) for j in frames + [k]},
        frames,
        LocalMapConfig(normal_radius_m=2.0),
    )
    scan = voxel_down_sample(reader.scan(k).points_velo, 0.1)
    problem = IcpProblem(scan, local.points, local.normals)
    xi = np.array(
        [
            [0.3, -0.3, 0.1, 0.0, 0.0, np.deg2rad(1.5)],
            [-0.2, 0.2, -0.1, np.deg2rad(0.5), 0.0, np.deg2rad(-1.0)],
        ]
    )
    result = Open3dEngine(IcpConfig(max_correspondence_m=2.0)).register(problem, se3_exp(xi))
    for T in result.T_map_scan:
        dt_mm, dr_deg = errors_mm_deg(np.eye(4), T)
        # KITTI's ground truth is itself good to a few centimetres.
        assert dt_mm < 100.0 and dr_deg < 0.3, (dt_mm, dr_deg)
    assert np.all(result.fitness > 0.9) and np.all(result.iterations >= 2)
