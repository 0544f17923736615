"""The built-in simulator: KITTI layout, KITTI-like scans, true ground truth, degenerate stretches.

Two simulated sequences are shared by the tests: a short 10 Hz drive at reduced resolution with a
noise-free IMU (reading back, registration, IMU), and a long sparse drive at full resolution (one
scan every 4 s, so the ~740 m route has tunnel and field stretches long enough to be degenerate).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader, OxtsRecords
from neucov.datasets.kitti_writer import KITTI_TR_SEQ00
from neucov.errors import ConfigError
from neucov.sim import SimConfig, simulate_sequence
from neucov.sim.route import build_route
from neucov.sim.world import build_world

GRAVITY = 9.80665
QUIET_IMU = dict(
    imu_accel_noise_mps2=0.0,
    imu_gyro_noise_radps=0.0,
    imu_accel_bias_mps2=0.0,
    imu_gyro_bias_radps=0.0,
)


@pytest.fixture(scope="module")
def short_drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim_short")
    result = simulate_sequence(
        root, "00", SimConfig(n_scans=30, n_beams=32, n_azimuth=500, **QUIET_IMU)
    )
    return result, KittiOdometryReader(root, "00")


@pytest.fixture(scope="module")
def long_drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim_long")
    result = simulate_sequence(root, "07", SimConfig(n_scans=24, scan_rate_hz=0.25, seed=3))
    info = json.loads((root / "sequences" / "07" / "sim_info.json").read_text())
    return result, KittiOdometryReader(root, "07"), info


def test_reader_loads_the_simulated_sequence(short_drive):
    result, reader = short_drive
    info = json.loads((reader.sequence_dir / "sim_info.json").read_text())
    assert len(reader) == result.n_scans == 30
    assert all(reader.has_scan(f) for f in range(30))
    np.testing.assert_allclose(reader.calib.T_cam0_velo, KITTI_TR_SEQ00, atol=1e-12)
    np.testing.assert_allclose(reader.times_s, np.arange(30) * 0.1, atol=1e-9)
    poses = reader.poses_world_velo
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    # Consecutive LiDAR positions are as far apart as the stations the drive recorded.
    stations = np.array([f["station_m"] for f in info["frames"]])
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, np.diff(stations), rtol=2e-3)
    for frame in (0, 17, 29):
        scan, labels = reader.scan(frame), reader.labels(frame)
        assert len(scan) == len(labels.semantic) == info["frames"][frame]["points"] > 10_000
        assert np.all((scan.reflectance >= 0) & (scan.reflectance <= 1))
    imu = reader.imu()
    # 100 Hz OXTS from the first scan to the last: every tenth record falls on a scan.
    assert imu is not None and len(imu.times_s) == 291
    np.testing.assert_allclose(imu.times_s, np.arange(291) / 100.0, atol=1e-6)
    np.testing.assert_allclose(imu.times_s[::10], reader.times_s, atol=1e-6)
    np.testing.assert_array_equal(imu.frames, np.minimum(np.arange(291) // 10, 29))
    assert {name: frames for name, frames in info["segments"].items()} == result.segments
    calib = dict(
        line.split(":", 1)
        for line in (reader.sequence_dir / "calib_imu_to_velo.txt").read_text().splitlines()
    )
    np.testing.assert_array_equal(np.fromstring(calib["R"], sep=" "), np.eye(3).ravel())
    np.testing.assert_array_equal(np.fromstring(calib["T"], sep=" "), np.zeros(3))


def test_full_resolution_scan_is_kitti_like(long_drive):
    result, reader, _ = long_drive
    frame = result.segments["street"][1]
    scan, labels = reader.scan(frame), reader.labels(frame)
    assert 100_000 <= len(scan) <= 130_000
    r = np.linalg.norm(scan.points_velo, axis=1)
    assert r.min() >= 2.5 and r.max() <= 120.0
    xy = np.linalg.norm(scan.points_velo[:, :2], axis=1)
    near_road = (labels.semantic == 40) & (xy > 4.0) & (xy < 10.0)
    assert near_road.sum() > 1000
    assert abs(np.median(scan.points_velo[near_road, 2]) + 1.73) < 0.05
    assert {10, 40, 48, 50, 80}.issubset(set(np.unique(labels.semantic)))
    assert np.unique(labels.instance[labels.semantic == 10]).min() > 0  # cars are numbered


def test_point_count_and_ranges_match_real_kitti(long_drive, kitti_root):
    result, reader, _ = long_drive
    real = KittiOdometryReader(kitti_root, "00").scan(0)
    sim = reader.scan(result.segments["street"][1])
    assert abs(len(sim) - len(real)) / len(real) < 0.15
    r_real = np.linalg.norm(real.points_velo, axis=1)
    r_sim = np.linalg.norm(sim.points_velo, axis=1)
    # Most returns are near (ground and facades) in both; compare the quartiles loosely.
    q_real, q_sim = np.percentile(r_real, [25, 50, 75]), np.percentile(r_sim, [25, 50, 75])
    np.testing.assert_allclose(q_sim, q_real, rtol=0.5)


def test_ground_truth_registers_consecutive_scans(short_drive):
    _, reader = short_drive
    poses = reader.poses_world_velo
    ground = [40, 44, 48, 49, 72]
    for k in (3, 14, 25):
        target = reader.scan(k).points_velo
        source = reader.scan(k + 1).points_velo
        # Ground rings sit at the same ranges in every scan, so the identity matches them well
        # whatever the motion: judge the alignment on everything that stands.
        source = source[~np.isin(reader.labels(k + 1).semantic, ground)]
        T_k_k1 = np.linalg.inv(poses[k]) @ poses[k + 1]
        tree = cKDTree(target)
        moved = source @ T_k_k1[:3, :3].T + T_k_k1[:3, 3]
        d_gt = np.median(tree.query(moved)[0])
        d_identity = np.median(tree.query(source)[0])
        assert d_gt < 0.1
        assert d_gt < d_identity / 3


def _point_to_plane_hessian(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues (6,) ascending and eigenvectors (6, 6) of sum J^T J, J = [n^T, (p x n)^T]."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0, max_nn=100))
    n = np.asarray(cloud.normals)
    J = np.hstack([n, np.cross(points, n)])
    return np.linalg.eigh(J.T @ J)


def test_tunnel_and_field_are_degenerate(long_drive):
    result, reader, _ = long_drive
    middle = {name: frames[len(frames) // 2] for name, frames in result.segments.items()}
    street = result.segments["street"][1]
    w_street, _ = _point_to_plane_hessian(reader.scan(street).points_velo)
    w_tunnel, v_tunnel = _point_to_plane_hessian(reader.scan(middle["tunnel"]).points_velo)
    w_field, v_field = _point_to_plane_hessian(reader.scan(middle["field"]).points_velo)
    assert w_tunnel[0] < w_street[0] / 50
    assert abs(v_tunnel[0, 0]) > 0.98  # along the driving direction (LiDAR x)
    assert w_field[0] < w_street[0] / 50
    assert w_field[1] < w_street[0] / 4  # the second direction is weak too
    for i in (0, 1):  # both lie in the span of x, y and yaw
        assert np.linalg.norm(v_field[[0, 1, 5], i]) > 0.98
    # The street itself is well constrained in every direction compared with ground alone.
    assert w_street[0] > 20 * w_field[0]


def test_same_seed_same_files_and_another_seed_another_world(tmp_path):
    small = dict(n_scans=3, n_beams=8, n_azimuth=120)
    calls = []
    a = simulate_sequence(
        tmp_path / "a", "00", SimConfig(seed=5, **small), lambda d, t: calls.append((d, t))
    )
    simulate_sequence(tmp_path / "b", "00", SimConfig(seed=5, **small))
    simulate_sequence(tmp_path / "c", "00", SimConfig(seed=6, **small))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    files = sorted(p.relative_to(a.root) for p in a.root.rglob("*") if p.is_file())
    assert len(files) > 15
    for rel in files:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    scan = Path("sequences/00/velodyne/000000.bin")
    assert (tmp_path / "a" / scan).read_bytes() != (tmp_path / "c" / scan).read_bytes()
    route = build_route(300.0)
    worlds = [build_world(route, np.random.default_rng(s)) for s in (1, 1, 2)]
    assert worlds[0].n_triangles == worlds[1].n_triangles
    np.testing.assert_array_equal(worlds[0].instance, worlds[1].instance)
    assert worlds[0].n_triangles != worlds[2].n_triangles


def test_noise_free_imu_matches_the_ground_truth_motion(short_drive):
    _, reader = short_drive
    all_records = reader.oxts()
    np.testing.assert_allclose(np.diff(all_records.times_s), 0.01, atol=1e-6)  # 100 Hz
    # The records at the scan times (every tenth) against the scans' ground-truth poses.
    oxts = OxtsRecords(all_records.times_s[::10], all_records.fields[::10])
    np.testing.assert_allclose(oxts.times_s, reader.times_s, atol=1e-6)
    poses = reader.poses_world_velo
    dt = np.diff(reader.times_s)
    # Gyro: Simpson's rule over two scan intervals gives the relative rotation of the poses
    # (fourth order in dt; the trapezoid's error would be ~1e-2 rad/s in the turn's ramps).
    rel = Rotation.from_matrix(np.linalg.inv(poses[:-2, :3, :3]) @ poses[2:, :3, :3]).as_rotvec()
    rate = rel / (2 * dt[0])
    gyro = oxts.gyro_radps
    simpson = (gyro[:-2] + 4 * gyro[1:-1] + gyro[2:]) / 6
    assert np.abs(rate).max() > 0.3  # the short drive is in the turn
    np.testing.assert_allclose(simpson, rate, atol=2e-3)
    # Accelerometer: R f + g equals the (fourth-order) second derivative of the positions.
    p = poses[:, :3, 3]
    a_gt = (-p[4:] + 16 * p[3:-1] - 30 * p[2:-2] + 16 * p[1:-3] - p[:-4]) / (12 * dt[0] ** 2)
    f_world = np.einsum("nij,nj->ni", poses[2:-2, :3, :3], oxts.accel_mps2[2:-2])
    # The world frame is the first LiDAR frame, tilted by its roll and pitch (OXTS signs).
    R_level_first = Rotation.from_euler("ZYX", [0.0, oxts.pitch[0], oxts.roll[0]])
    gravity_world = R_level_first.inv().apply([0.0, 0.0, -GRAVITY])
    np.testing.assert_allclose(f_world + gravity_world, a_gt, atol=0.02)
    assert np.abs(a_gt[:, :2]).max() > 1.0  # the check sees real horizontal accelerations
    # Roll, pitch and heading: R_map_velo = Rz(yaw) Ry(pitch) Rx(roll), seen from the first frame.
    R_map = Rotation.from_euler("ZYX", np.column_stack([oxts.yaw, oxts.pitch, oxts.roll]))
    np.testing.assert_allclose((R_map[0].inv() * R_map).as_matrix(), poses[:, :3, :3], atol=1e-9)
    speed_gt = np.linalg.norm(p[2:] - p[:-2], axis=1) / (2 * dt[0])
    np.testing.assert_allclose(oxts.vf[1:-1], speed_gt, rtol=0.01)


def test_imu_noise_and_bias_are_as_configured(tmp_path):
    small = dict(n_scans=400, n_beams=2, n_azimuth=16)
    noisy = dict(
        imu_accel_noise_mps2=0.05,
        imu_gyro_noise_radps=0.002,
        imu_accel_bias_mps2=0.02,
        imu_gyro_bias_radps=0.0005,
    )
    simulate_sequence(tmp_path / "clean", "00", SimConfig(**small, **QUIET_IMU))
    simulate_sequence(tmp_path / "noisy", "00", SimConfig(**small, **noisy))
    clean = KittiOdometryReader(tmp_path / "clean", "00").oxts()
    dirty = KittiOdometryReader(tmp_path / "noisy", "00").oxts()
    info = json.loads((tmp_path / "noisy/sequences/00/sim_info.json").read_text())
    n = len(clean)
    for field, sigma, key, bias in (
        ("accel_mps2", 0.05, "accel_mps2", 0.02),
        ("gyro_radps", 0.002, "gyro_radps", 0.0005),
    ):
        error = getattr(dirty, field) - getattr(clean, field)
        np.testing.assert_allclose(error.std(axis=0), sigma, rtol=0.15)
        drawn = np.array(info["imu_bias"][key])
        np.testing.assert_allclose(np.abs(drawn), bias)
        np.testing.assert_allclose(error.mean(axis=0), drawn, atol=4 * sigma / np.sqrt(n))


def test_route_heading_follows_its_curvature_and_turns_ninety_degrees():
    route = build_route(400.0)
    turn = next(p for p in route.pieces if p.name == "turn")
    h = route.heading(np.array([turn.start_m, turn.end_m]))
    assert h[1] - h[0] == pytest.approx(np.pi / 2, abs=1e-6)
    # Positions move at unit speed along the heading (finite differences over 1 m).
    s = np.linspace(route.start_m + 1, route.end_m - 1, 500)
    d = (route.point(s + 0.5) - route.point(s - 0.5)) / 1.0
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-3)
    np.testing.assert_allclose(np.arctan2(d[:, 1], d[:, 0]), route.heading(s), atol=1e-3)
    # A point to the left lies on the left: its offset is the heading turned by +90 degrees.
    offset = route.point(s, 2.0) - route.point(s)
    np.testing.assert_allclose(
        offset,
        2.0 * np.column_stack([-np.sin(route.heading(s)), np.cos(route.heading(s))]),
        atol=1e-9,
    )


def test_varied_routes_differ_between_sequences_and_repeat_for_the_same_one():
    def layout(route):
        return [(p.name, round(p.length_m, 6), round(p.turn_rad, 9)) for p in route.pieces]

    default = layout(build_route(500.0))
    drawn = [layout(build_route(500.0, rng=np.random.default_rng(s))) for s in range(8)]
    assert [name for name, _, _ in default] == [
        "street", "tunnel", "street", "turn", "street", "field", "street"
    ]  # fmt: skip
    assert drawn[0] == layout(build_route(500.0, rng=np.random.default_rng(0)))
    assert len({tuple(d) for d in drawn}) == 8
    orders = {tuple(name for name, _, _ in d if name != "street") for d in drawn}
    assert len(orders) > 1
    turns = [next(t for name, _, t in d if name == "turn") for d in drawn]
    assert min(turns) < 0 < max(turns)  # both sides
    assert all(np.deg2rad(60) - 1e-9 <= abs(t) <= np.deg2rad(120) + 1e-9 for t in turns)
    for d in drawn:  # every stretch is there, and the pieces cover the same drive
        assert {name for name, _, _ in d} == {"street", "tunnel", "turn", "field"}
        assert sum(length for _, length, _ in d) == pytest.approx(500.0 + 120.0)


def test_the_imu_rate_resolves_the_motion_between_scans(tmp_path):
    """The 100 Hz records, each held over its 10 ms (the filter's zero-order hold), carry one
    scan's true pose to the next far better than one record per scan does (what a 10 Hz IMU
    gives): the reason the OXTS runs at 100 Hz."""
    from neucov.kalman import ImuNoise, NavState, propagate_records

    small = dict(n_scans=40, n_beams=2, n_azimuth=16, speed_mps=12.0, **QUIET_IMU)
    errors = {}
    for rate in (100.0, 10.0):
        root = tmp_path / f"imu{rate:g}"
        simulate_sequence(root, "03", SimConfig(imu_rate_hz=rate, varied_routes=True, **small))
        reader = KittiOdometryReader(root, "03")
        imu = reader.imu()
        assert len(imu.times_s) == (391 if rate == 100.0 else 40)
        rows = np.searchsorted(imu.times_s, reader.times_s - 1e-7)
        # In the map frame (z up, where gravity is exact) with the OXTS's true velocity: poses
        # alone would give velocities whose own error is of the size measured here.
        oxts = reader.oxts()
        rpy = np.column_stack([oxts.yaw, oxts.pitch, oxts.roll])[rows]
        R_map = Rotation.from_euler("ZYX", rpy).as_matrix()
        T = reader.poses_world_velo.copy()
        T[:, :3, :3] = R_map
        T[:, :3, 3] = np.einsum("ij,nj->ni", R_map[0], reader.poses_world_velo[:, :3, 3])
        heading = Rotation.from_euler("Z", oxts.yaw[rows][:, None]).as_matrix()
        v = np.einsum("nij,nj->ni", heading, np.column_stack([oxts.vf, oxts.vl, oxts.vu])[rows])
        noise = ImuNoise(gravity_mps2=GRAVITY)
        worst = 0.0
        for k in range(2, len(T) - 2):
            start = NavState(T[k, :3, :3], T[k, :3, 3], v[k], np.zeros(3), np.zeros(3))
            end, _ = propagate_records(start, np.eye(9), imu, rows[k], rows[k + 1], noise)
            worst = max(worst, float(np.linalg.norm(end.p_world - T[k + 1, :3, 3])))
        errors[rate] = worst
    assert errors[100.0] < 2e-3  # metres, over 0.1 s at 12 m/s through a turn
    assert errors[10.0] > 5 * errors[100.0], errors


def test_bad_parameters_are_refused_with_their_name(tmp_path):
    with pytest.raises(ConfigError, match="sim.dropout.*got 1.0"):
        build_config({"sim": {"n_scans": 3, "dropout": 1.0}})
    with pytest.raises(ValidationError, match="n_scans"):
        SimConfig(n_scans=1)
