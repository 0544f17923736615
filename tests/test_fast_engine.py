"""The fast engine against independent references: scipy's KD-tree, numpy's solver, scipy's
rotations and, trial by trial from the same initial poses, Open3D's registration_icp (synthetic
scenes always; the real KITTI sample when it is present)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from neucov.errors import NeucovError
from neucov.icp.engine import IcpConfig, IcpProblem
from neucov.icp.fast_engine import FastEngine, ldlt_solve_batched, open3d_vec6_to_matrix
from neucov.icp.nn_grid import build_grid

o3d = pytest.importorskip("open3d")

TOL_M, TOL_DEG = 0.01, 0.05


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """exp of a twist [u; omega] (translation first), closed form."""
    u, w = xi[:3], xi[3:]
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    if th < 1e-12:
        R, V = np.eye(3) + K, np.eye(3) + K / 2
    else:
        R = np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K
        V = np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ u
    return T


def initial_poses(n: int, seed: int, sigma_m: float, sigma_deg: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    sigma = np.r_[[sigma_m] * 3, [np.deg2rad(sigma_deg)] * 3]
    return np.stack([se3_exp(rng.normal(size=6) * sigma) for _ in range(n)])


def open3d_icp(problem: IcpProblem, T0: np.ndarray, params: IcpConfig):
    """Open3D's legacy point-to-plane registration_icp from each initial pose, one thread."""
    reg = o3d.pipelines.registration
    o3d.utility.set_max_threads(1)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(problem.scan_points))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(problem.map_points))
    tgt.normals = o3d.utility.Vector3dVector(problem.map_normals)
    crit = reg.ICPConvergenceCriteria(
        relative_fitness=params.relative_fitness,
        relative_rmse=params.relative_rmse,
        max_iteration=params.max_iterations,
    )
    est = reg.TransformationEstimationPointToPlane()
    out = [reg.registration_icp(src, tgt, params.max_correspondence_m, T, est, crit) for T in T0]
    return np.stack([r.transformation for r in out]), np.array([r.fitness for r in out])


def pose_gaps(Ta: np.ndarray, Tb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) of Ta^-1 Tb for (n, 4, 4) stacks."""
    D = np.linalg.inv(Ta) @ Tb
    cos = np.clip((np.trace(D[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.linalg.norm(D[:, :3, 3], axis=1), np.degrees(np.arccos(cos))


def agreement(Ta: np.ndarray, Tb: np.ndarray) -> float:
    dt, dr = pose_gaps(Ta, Tb)
    return float(np.mean((dt < TOL_M) & (dr < TOL_DEG)))


def _plane(rng, centre, u, v, extent, spacing, normal):
    """Points on a plane patch, a lattice shaken inside the plane: no exactly tied neighbours."""
    a = np.arange(-extent[0], extent[0] + 1e-9, spacing)
    b = np.arange(-extent[1], extent[1] + 1e-9, spacing)
    A, B = (g.reshape(-1, 1) for g in np.meshgrid(a, b, indexing="ij"))
    A = A + rng.uniform(-0.35, 0.35, A.shape) * spacing
    B = B + rng.uniform(-0.35, 0.35, B.shape) * spacing
    pts = centre + A * u + B * v
    return pts, np.broadcast_to(normal, pts.shape)


def street_scene(spacing: float, jitter: float, seed: int):
    """Ground, two facades, a tilted ramp and a box: points (K, 3) and exact unit normals."""
    rng = np.random.default_rng(seed)
    ex, ey, ez = np.eye(3)
    tilt = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    tu = np.cross(tilt, ey)
    tu /= np.linalg.norm(tu)
    parts = [
        _plane(rng, np.zeros(3), ex, ey, (20, 12), spacing, ez),
        _plane(rng, np.array([0, 12, 4]), ex, ez, (20, 4), spacing, -ey),
        _plane(rng, np.array([0, -12, 4]), ex, ez, (20, 4), spacing, ey),
        _plane(rng, np.array([8, 3, 1.5]), tu, np.cross(tilt, tu), (3, 3), spacing, tilt),
        _plane(rng, np.array([-6, -4, 1]), ey, ez, (1.5, 1), spacing, -ex),
        _plane(rng, np.array([-3, -4, 1]), ey, ez, (1.5, 1), spacing, ex),
        _plane(rng, np.array([-4.5, -4, 2]), ex, ey, (1.5, 1.5), spacing, ez),
    ]
    pts = np.concatenate([p for p, _ in parts])
    nrm = np.concatenate([n for _, n in parts])
    keep = rng.random(len(pts)) < 0.8
    pts = pts[keep] + rng.normal(scale=jitter, size=(keep.sum(), 3)) * (jitter > 0)
    return pts, np.ascontiguousarray(nrm[keep])


def corridor_scene(spacing: float, seed: int):
    """A corridor along x (walls y = +-2, floor and ceiling z = 0, 3): unobservable along x."""
    rng = np.random.default_rng(seed)
    ex, ey, ez = np.eye(3)
    parts = [
        _plane(rng, np.array([0, 0, 0]), ex, ey, (30, 2), spacing, ez),
        _plane(rng, np.array([0, 0, 3]), ex, ey, (30, 2), spacing, -ez),
        _plane(rng, np.array([0, 2, 1.5]), ex, ez, (30, 1.5), spacing, -ey),
        _plane(rng, np.array([0, -2, 1.5]), ex, ez, (30, 1.5), spacing, ey),
    ]
    return np.concatenate([p for p, _ in parts]), np.concatenate([n for _, n in parts])


@pytest.fixture(scope="module")
def street() -> IcpProblem:
    map_pts, map_nrm = street_scene(spacing=1.0, jitter=0.0, seed=1)
    scan, _ = street_scene(spacing=0.25, jitter=0.01, seed=2)
    scan = scan[np.linalg.norm(scan[:, :2], axis=1) < 15]
    return IcpProblem(scan, map_pts, np.ascontiguousarray(map_nrm))


# -- the exact nearest-neighbour grid ------------------------------------------------------------


def test_grid_numpy_build_equals_native_build():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (1500, 3)) * [1, 1, 0.2]
    nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    a = build_grid(pts, nrm, 1.5, backend="native")
    b = build_grid(pts, nrm, 1.5, backend="numpy")
    for name in ("origin", "dims", "start", "cand", "dc", "rho"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_grid_of_a_map_with_empty_blocks_is_exact_and_equals_the_numpy_build():
    # Two patches 40 m apart: most blocks of the padded box are far from both. The native build
    # works over the blocks near the map only and fills the others as listing nothing; its
    # arrays must equal the numpy twin's (built over every cell), and queries anywhere must get
    # the KD-tree's answer.
    rng = np.random.default_rng(4)
    patch = rng.uniform(-3, 3, (800, 3)) * [1, 1, 0.3]
    pts = np.vstack([patch, patch[::2] + [40.0, 25.0, 0.0]])
    nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    a = build_grid(pts, nrm, 1.0, backend="native")
    b = build_grid(pts, nrm, 1.0, backend="numpy")
    for name in ("origin", "dims", "start", "cand", "dc", "rho"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    empty_cells = np.mean(np.diff(a.start) == 0)
    assert empty_cells > 0.8
    q = np.vstack([rng.uniform([-5, -5, -2], [45, 30, 2], (20000, 3)), patch + 0.3])
    j, _ = a.to_torch("cpu").nearest(torch.as_tensor(q))
    d_ref, j_ref = cKDTree(pts).query(q)
    inside = d_ref < 1.0
    assert inside.sum() > 500 and (~inside).sum() > 10000
    np.testing.assert_array_equal(j.numpy(), np.where(inside, j_ref, -1))


@pytest.mark.parametrize("cell_m, extra_m", [(0.5, 0.25), (0.3, 0.0), (1.0, 0.5)])
def test_grid_nearest_is_the_kdtree_nearest(cell_m, extra_m):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-10, 10, (2000, 3)) * [1, 1, 0.2]
    grid = build_grid(pts, np.zeros_like(pts), 2.0, cell_m=cell_m, extra_m=extra_m)
    q = rng.uniform(-14, 14, (40000, 3)) * [1, 1, 0.3]  # many queries outside the map
    j, d2 = grid.to_torch("cpu").nearest(torch.as_tensor(q))
    d_ref, j_ref = cKDTree(pts).query(q)
    inside = d_ref < 2.0
    assert inside.mean() > 0.3 and (~inside).mean() > 0.1
    np.testing.assert_array_equal(j.numpy(), np.where(inside, j_ref, -1))
    np.testing.assert_allclose(np.sqrt(d2.numpy()[inside]), d_ref[inside], rtol=1e-12)


# -- Open3D's update step ------------------------------------------------------------------------


def test_ldlt_solves_like_a_dense_solver_and_zeroes_a_null_direction():
    rng = np.random.default_rng(2)
    G = rng.normal(size=(64, 6, 9))
    A, b = G @ G.transpose(0, 2, 1), rng.normal(size=(64, 6))
    x = ldlt_solve_batched(torch.as_tensor(A), torch.as_tensor(b)).numpy()
    np.testing.assert_allclose(x, np.linalg.solve(A, b[..., None])[..., 0], rtol=1e-9, atol=1e-9)
    A[:, 3, :], A[:, :, 3] = 0.0, 0.0  # an exactly unobservable direction, as in a corridor
    x = ldlt_solve_batched(torch.as_tensor(A), torch.as_tensor(b)).numpy()
    assert np.all(x[:, 3] == 0.0)
    keep = [0, 1, 2, 4, 5]
    ref = np.linalg.solve(A[:, keep][:, :, keep], b[:, keep, None])[..., 0]
    np.testing.assert_allclose(x[:, keep], ref, rtol=1e-9, atol=1e-9)


def test_update_matrix_is_open3d_euler_composition_not_exp():
    x = np.random.default_rng(3).normal(size=(16, 6)) * 0.4
    U = open3d_vec6_to_matrix(torch.as_tensor(x)).numpy()
    R = Rotation.from_euler("ZYX", x[:, [2, 1, 0]]).as_matrix()  # Rz(x2) Ry(x1) Rx(x0)
    np.testing.assert_allclose(U[:, :3, :3], R, atol=1e-15)
    np.testing.assert_array_equal(U[:, :3, 3], x[:, 3:])
    assert not np.allclose(U[0], se3_exp(np.r_[x[0, 3:], x[0, :3]]), atol=1e-6)


# -- whole trials against Open3D -----------------------------------------------------------------


@pytest.mark.parametrize("device", ["native", "cpu"])
def test_street_trials_match_open3d(street, device):
    params = IcpConfig(max_correspondence_m=1.5)
    T0 = initial_poses(24, seed=4, sigma_m=0.4, sigma_deg=3.0)
    T_ref, fit_ref = open3d_icp(street, T0, params)
    res = FastEngine(params, device=device).register(street, T0)
    assert agreement(T_ref, res.T_map_scan) >= 0.99
    np.testing.assert_allclose(res.fitness, fit_ref, atol=2.0 / len(street.scan_points))
    assert np.all((res.iterations >= 1) & (res.iterations <= params.max_iterations))
    moved, _ = pose_gaps(T0, res.T_map_scan)
    assert np.median(moved) > 0.1  # the trials did work, so agreement is not trivial


def test_corridor_axis_stays_where_it_started_as_in_open3d():
    map_pts, map_nrm = corridor_scene(spacing=0.8, seed=5)
    scan, _ = corridor_scene(spacing=0.2, seed=6)
    scan = scan[np.abs(scan[:, 0]) < 12]
    problem = IcpProblem(scan, map_pts, map_nrm)
    params = IcpConfig(max_correspondence_m=1.0)
    T0 = initial_poses(12, seed=7, sigma_m=0.3, sigma_deg=0.0)  # pure translations
    T_ref, _ = open3d_icp(problem, T0, params)
    for device in ("native", "cpu"):
        T = FastEngine(params, device=device).register(problem, T0).T_map_scan
        assert agreement(T_ref, T) >= 0.99, device
        # x is unobservable: it stays where it started (up to the yaw-induced mixing of y into x)
        np.testing.assert_allclose(T[:, 0, 3], T0[:, 0, 3], atol=2e-3)
        np.testing.assert_allclose(T[:, 1:3, 3], 0.0, atol=2e-3)  # y, z recovered
    assert np.abs(T0[:, 0, 3]).max() > 0.2


def test_reuse_rule_changes_nothing(street):
    # Without reuse every search is a quick one (the nearest point only, no bound); with it, the
    # points that move more than 0.1 m between passes search quickly and keep the cheaper bound,
    # the others search fully: starts 0.5 m / 4 deg away exercise all three.
    params = IcpConfig(max_correspondence_m=1.5)
    T0 = initial_poses(8, seed=8, sigma_m=0.5, sigma_deg=4.0)
    with_reuse = FastEngine(params, device="native", reuse=True)
    a = with_reuse.register(street, T0)
    b = FastEngine(params, device="native", reuse=False).register(street, T0)
    assert with_reuse.last_stats["reuse_fraction"] > 0.3
    np.testing.assert_array_equal(a.T_map_scan, b.T_map_scan)
    np.testing.assert_array_equal(a.iterations, b.iterations)


def test_a_thread_reuses_the_searches_of_its_previous_trials(street):
    # A second trial that starts where the first ended finds every point's neighbour certified by
    # the first trial's buffers on the same thread: almost no search, and the result a fresh
    # engine gives from that start.
    params = IcpConfig(max_correspondence_m=1.5)
    T0 = initial_poses(1, seed=9, sigma_m=0.3, sigma_deg=2.0)
    one = FastEngine(params, device="native", n_threads=1)
    first = one.register(street, T0)
    searches_one = one.last_stats["searches"]
    both = FastEngine(params, device="native", n_threads=1)
    b = both.register(street, np.concatenate([T0, first.T_map_scan]))
    fresh = FastEngine(params, device="native", n_threads=1).register(street, first.T_map_scan)
    np.testing.assert_array_equal(
        b.T_map_scan, np.concatenate([first.T_map_scan, fresh.T_map_scan])
    )
    n_points = len(street.scan_points)
    assert both.last_stats["searches"] - searches_one < 0.1 * n_points


def test_a_trial_that_ends_where_the_previous_one_did_finds_its_neighbours_certified(street):
    # The same far start twice on one thread: the second trial's early passes overwrite the
    # buffers its predecessor left, but on arriving where that one converged it finds the
    # predecessor's last searches kept aside, so it searches about half as often (without that
    # second set of buffers 97% as often, measured), and ends where a fresh engine does.
    params = IcpConfig(max_correspondence_m=1.5)
    T0 = initial_poses(1, seed=9, sigma_m=0.3, sigma_deg=2.0)
    one = FastEngine(params, device="native", n_threads=1)
    first = one.register(street, T0)
    twice = FastEngine(params, device="native", n_threads=1)
    both = twice.register(street, np.concatenate([T0, T0]))
    np.testing.assert_array_equal(both.T_map_scan, np.concatenate([first.T_map_scan] * 2))
    np.testing.assert_array_equal(both.iterations, np.concatenate([first.iterations] * 2))
    searches_first = one.last_stats["searches"]
    assert twice.last_stats["searches"] - searches_first < 0.75 * searches_first


def test_coarse_phase_ends_where_open3d_does_with_fewer_point_visits(street):
    fast = IcpConfig(engine="fast", max_correspondence_m=1.5)
    coarse = IcpConfig(engine="fast", max_correspondence_m=1.5, coarse_stride=4)
    T0 = initial_poses(32, seed=21, sigma_m=0.4, sigma_deg=3.0)
    T_ref, fit_ref = open3d_icp(street, T0, fast)
    exact = FastEngine(fast, device="native")
    exact.register(street, T0)
    engine = FastEngine(coarse, device="native")
    res = engine.register(street, T0)
    assert agreement(T_ref, res.T_map_scan) >= 0.99
    np.testing.assert_allclose(res.fitness, fit_ref, atol=2.0 / len(street.scan_points))
    # Searches are the kernel's cost (a reused neighbour is a few multiply-adds): 47% measured.
    assert engine.last_stats["searches"] < 0.6 * exact.last_stats["searches"]
    moved, _ = pose_gaps(T0, res.T_map_scan)
    assert np.median(moved) > 0.1


def test_coarse_phase_reruns_the_trials_open3d_stops_at_its_cap(street):
    # At 3 iterations most trials are still moving when Open3D stops them: the coarse phase
    # must give those back as Open3D's own loop from the start, not its further-converged pose.
    capped = IcpConfig(engine="fast", max_correspondence_m=1.5, max_iterations=3)
    T0 = initial_poses(24, seed=22, sigma_m=1.0, sigma_deg=5.0)
    T_ref, _ = open3d_icp(street, T0, capped)
    engine = FastEngine(capped.model_copy(update={"coarse_stride": 4}), device="native")
    res = engine.register(street, T0)
    assert agreement(T_ref, res.T_map_scan) >= 0.99
    assert engine.last_stats["coarse_restarts"] >= len(T0) // 2
    converged = FastEngine(capped.model_copy(update={"max_iterations": 30}), device="native")
    far = converged.register(street, T0).T_map_scan
    assert agreement(T_ref, far) < 0.5  # the cap matters here, so the test can fail


def test_coarse_phase_is_refused_where_it_cannot_run():
    with pytest.raises(ValueError, match="engine is 'open3d'"):
        IcpConfig(coarse_stride=8)
    with pytest.raises(ValueError, match="whole scan"):
        IcpConfig(engine="fast", coarse_stride=1)
    with pytest.raises(NeucovError, match="needs the native kernel"):
        FastEngine(IcpConfig(engine="fast", coarse_stride=8), device="cpu")


def test_grid_cache_follows_the_problem_not_its_id():
    # A shard reuses one engine for many scans and frees each problem before making the next, so
    # a new problem can get the freed one's id(). A cache keyed on id() would then pair the new
    # scan with the old map. Provoke the reuse (bounded), then compare with a fresh engine.
    params = IcpConfig(max_correspondence_m=1.5)
    T0 = initial_poses(4, seed=3, sigma_m=0.5, sigma_deg=3.0)
    scan, _ = street_scene(spacing=0.3, jitter=0.01, seed=21)
    scan = scan[np.linalg.norm(scan[:, :2], axis=1) < 15]
    map_pts, map_nrm = street_scene(spacing=1.0, jitter=0.0, seed=11)
    map_nrm = np.ascontiguousarray(map_nrm)
    moved = map_pts + [0.0, 0.0, 0.6]
    shared = FastEngine(params, device="native")
    first = IcpProblem(scan, map_pts, map_nrm)
    shared.register(first, T0)
    old_id = id(first)
    del first
    for _ in range(10_000):
        second = IcpProblem(scan, moved, map_nrm)
        if id(second) == old_id:
            break
    want = FastEngine(params, device="native").register(second, T0).T_map_scan
    np.testing.assert_array_equal(shared.register(second, T0).T_map_scan, want)


def test_no_correspondence_keeps_the_initial_pose(street):
    T0 = np.eye(4)[None].repeat(2, axis=0)
    T0[:, 2, 3] = [100.0, -80.0]  # far above and below the map
    for device in ("native", "cpu"):
        res = FastEngine(IcpConfig(), device=device).register(street, T0)
        np.testing.assert_array_equal(res.T_map_scan, T0)
        np.testing.assert_array_equal(res.fitness, 0.0)
        np.testing.assert_array_equal(res.inlier_rmse, 0.0)
        np.testing.assert_array_equal(res.iterations, 1)  # Open3D: one identity update, then stop


def test_bad_pose_shape_is_refused(street):
    with pytest.raises(NeucovError, match=r"\(n, 4, 4\)"):
        FastEngine(IcpConfig(), device="native").register(street, np.eye(4))


# -- real KITTI ----------------------------------------------------------------------------------


def _kitti_problem(root, k: int) -> IcpProblem:
    """Scan k (0.1 m voxels) against scans k-20..k+10 (not k) moved into scan k's frame (1 m)."""
    calib = (root / "sequences" / "00" / "calib.txt").read_text().splitlines()
    Tr = np.eye(4)
    Tr_line = next(line for line in calib if line.startswith("Tr:"))
    Tr[:3] = np.array(Tr_line.split()[1:], float).reshape(3, 4)
    cam = np.loadtxt(root / "poses" / "00.txt", max_rows=k + 11).reshape(-1, 3, 4)
    T_world_velo = [np.linalg.inv(Tr) @ np.vstack([P, [0, 0, 0, 1]]) @ Tr for P in cam]

    def points(j):
        path = root / "sequences" / "00" / "velodyne" / f"{j:06d}.bin"
        return np.fromfile(path, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)

    merged = []
    for j in [j for j in range(k - 20, k + 11) if j != k]:
        T = np.linalg.inv(T_world_velo[k]) @ T_world_velo[j]
        merged.append(points(j) @ T[:3, :3].T + T[:3, 3])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(merged)))
    local_map = cloud.voxel_down_sample(1.0)
    local_map.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0, max_nn=30))
    scan = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points(k))).voxel_down_sample(0.1)
    return IcpProblem(
        np.asarray(scan.points), np.asarray(local_map.points), np.asarray(local_map.normals)
    )


@pytest.mark.kitti
def test_kitti_trials_match_open3d(kitti_root):
    problem = _kitti_problem(kitti_root, 25)
    params = IcpConfig()
    T0 = initial_poses(12, seed=25, sigma_m=1.0, sigma_deg=5.0)  # the paper's perturbations
    T_ref, fit_ref = open3d_icp(problem, T0, params)
    res = FastEngine(params, device="native").register(problem, T0)
    assert agreement(T_ref, res.T_map_scan) >= 0.99
    np.testing.assert_allclose(res.fitness, fit_ref, atol=5.0 / len(problem.scan_points))


@pytest.mark.kitti
def test_kitti_coarse_phase_matches_open3d(kitti_root):
    problem = _kitti_problem(kitti_root, 25)
    params = IcpConfig(engine="fast", coarse_stride=8)
    T0 = initial_poses(16, seed=26, sigma_m=1.0, sigma_deg=5.0)  # the paper's perturbations
    T_ref, _ = open3d_icp(problem, T0, params)
    res = FastEngine(params, device="native").register(problem, T0)
    assert agreement(T_ref, res.T_map_scan) >= 0.99
