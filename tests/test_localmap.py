"""Local maps: frame selection and edge policy, scan k's coordinates, Open3D's voxel centroids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from neucov.datasets import KittiOdometryReader
from neucov.errors import ConfigError, DataError
from neucov.generation.localmap import (
    LocalMapConfig,
    build_local_map,
    local_map_frames,
    voxel_down_sample,
)
from neucov.lie import se3_exp, se3_inv


def test_frames_interior_exclude_k():
    assert local_map_frames(50, range(100), 3, 2, "skip") == [47, 48, 49, 51, 52]
    assert local_map_frames(50, range(100), 0, 0, "partial") is None
    assert local_map_frames(50, range(100), 20, 10, "partial") == [
        f for f in range(30, 61) if f != 50
    ]


def test_edge_policy_at_sequence_ends_and_missing_scans():
    frames = range(10)
    assert local_map_frames(1, frames, 3, 2, "skip") is None
    assert local_map_frames(1, frames, 3, 2, "partial") == [0, 2, 3]
    assert local_map_frames(9, frames, 2, 2, "skip") is None
    assert local_map_frames(9, frames, 2, 2, "partial") == [7, 8]
    with_gap = [0, 1, 2, 4, 5, 6]
    assert local_map_frames(2, with_gap, 2, 2, "skip") is None
    assert local_map_frames(2, with_gap, 2, 2, "partial") == [0, 1, 4]
    # A lone frame has no neighbours: skipped even when partial maps are allowed.
    assert local_map_frames(0, [0], 2, 2, "partial") is None
    with pytest.raises(ConfigError, match="edge_policy"):
        local_map_frames(5, frames, 1, 1, "wrap")


def _open3d_like_voxels(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """A second implementation: Open3D's grid starts half a voxel below the minimum corner."""
    origin = points.min(axis=0) - 0.5 * voxel_m
    idx = np.floor((points - origin) / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    return sums / counts[:, None]


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def test_voxel_down_sample_gives_voxel_centroids():
    rng = np.random.default_rng(0)
    points = rng.uniform(-10.0, 10.0, size=(20_000, 3))
    ours = voxel_down_sample(points, 1.3)
    expected = _open3d_like_voxels(points, 1.3)
    assert ours.shape == expected.shape
    np.testing.assert_allclose(_sorted_rows(ours), _sorted_rows(expected), atol=1e-9)
    assert voxel_down_sample(np.empty((0, 3)), 1.0).shape == (0, 3)
    with pytest.raises(ValueError, match="voxel_m"):
        voxel_down_sample(points, 0.0)


def _world_and_scans():
    """Three walls and a floor in the world, seen by 5 scans from poses far from the origin."""
    rng = np.random.default_rng(1)
    n = 3000
    floor = np.column_stack([rng.uniform(480, 540, n), rng.uniform(-220, -200, n), np.zeros(n)])
    wall_a = np.column_stack([rng.uniform(480, 540, n), np.full(n, -200.0), rng.uniform(0, 4, n)])
    wall_b = np.column_stack([rng.uniform(480, 540, n), np.full(n, -220.0), rng.uniform(0, 4, n)])
    wall_c = np.column_stack([np.full(n, 540.0), rng.uniform(-220, -200, n), rng.uniform(0, 4, n)])
    world = np.concatenate([floor, wall_a, wall_b, wall_c])
    T_world_velo, scans = {}, {}
    for j in range(5):
        T = se3_exp(np.array([500.0 + 3 * j, -210.0 + 0.3 * j, 1.7, 0.01 * j, -0.02, 0.05 * j]))
        T_world_velo[j] = T
        visible = world[rng.random(len(world)) < 0.5]
        T_velo_world = se3_inv(T)
        scans[j] = visible @ T_velo_world[:3, :3].T + T_velo_world[:3, 3]
    return world, T_world_velo, scans


def test_map_is_in_scan_k_frame_and_never_contains_scan_k():
    world, T_world_velo, scans = _world_and_scans()
    k = 2
    marker_world = np.array([[521.0, -205.0, 2.0]])  # seen by scans 1 and 3 only
    marker_k = np.array([[0.5, 0.5, 0.5]])  # seen by scan k only, in its own frame
    scans = dict(scans)
    for j in (1, 3):
        T_velo_world = se3_inv(T_world_velo[j])
        scans[j] = np.vstack(
            [scans[j], marker_world @ T_velo_world[:3, :3].T + T_velo_world[:3, 3]]
        )
    scans[k] = np.vstack([scans[k], marker_k])

    frames = local_map_frames(k, range(5), 2, 2, "skip")
    # 1 mm voxels: every map point is one input point (or copies of one), so positions are exact.
    local = build_local_map(
        k,
        scans,
        T_world_velo,
        frames,
        LocalMapConfig(n_prev=2, n_next=2, map_voxel_m=0.001, normal_radius_m=1.0),
    )
    assert local.frames_used == (0, 1, 3, 4) and local.n_scans_used == 4 and not local.partial
    assert local.reference_frame == k

    # Every map point, moved to the world with scan k's pose, is a world point.
    T = T_world_velo[k]
    back = local.points @ T[:3, :3].T + T[:3, 3]
    d_world, _ = cKDTree(np.vstack([world, marker_world])).query(back)
    assert np.max(d_world) < 1e-6

    # The marker seen by scans 1 and 3 lands on one spot, its position in scan k's frame: exactly
    # one map point there (both copies fell in one voxel).
    T_k_world = se3_inv(T)
    expected = marker_world @ T_k_world[:3, :3].T + T_k_world[:3, 3]
    assert len(cKDTree(local.points).query_ball_point(expected[0], 0.01)) == 1
    assert cKDTree(local.points).query(expected)[0][0] < 1e-9
    # The point scan k alone saw is absent: nearest map point is far from it.
    assert cKDTree(local.points).query(marker_k)[0][0] > 0.3

    # Normals are unit and face the sensor of scan k (the origin).
    np.testing.assert_allclose(np.linalg.norm(local.normals, axis=1), 1.0, atol=1e-9)
    assert np.all(np.einsum("ij,ij->i", local.normals, -local.points) >= 0.0)


def test_partial_map_and_input_errors():
    _, T_world_velo, scans = _world_and_scans()
    frames = local_map_frames(0, range(5), 2, 2, "partial")
    settings = LocalMapConfig(n_prev=2, n_next=2, normal_radius_m=2.0, normal_max_nn=20,
                              edge_policy="partial")  # fmt: skip
    local = build_local_map(0, scans, T_world_velo, frames, settings)
    assert local.frames_used == (1, 2) and local.partial and local.edge_policy == "partial"
    with pytest.raises(ValueError, match="must not be in its own map"):
        build_local_map(
            0,
            scans,
            T_world_velo,
            [0, 1],
            LocalMapConfig(map_voxel_m=1.0, normal_radius_m=2.0, normal_max_nn=20),
        )
    missing = {j: s for j, s in scans.items() if j != 1}
    with pytest.raises(DataError, match="frame 1"):
        build_local_map(
            0,
            missing,
            T_world_velo,
            [1, 2],
            LocalMapConfig(map_voxel_m=1.0, normal_radius_m=2.0, normal_max_nn=20),
        )


def test_map_voxels_are_the_centroids_of_the_merged_cloud():
    _, T_world_velo, scans = _world_and_scans()
    local = build_local_map(
        2,
        scans,
        T_world_velo,
        [0, 1, 3, 4],
        LocalMapConfig(map_voxel_m=1.0, normal_radius_m=2.0, normal_max_nn=20),
    )
    T_k = se3_inv(T_world_velo[2])
    merged = np.concatenate(
        [
            scans[j] @ (T_k @ T_world_velo[j])[:3, :3].T + (T_k @ T_world_velo[j])[:3, 3]
            for j in (0, 1, 3, 4)
        ]
    )
    np.testing.assert_allclose(
        _sorted_rows(local.points), _sorted_rows(_open3d_like_voxels(merged, 1.0)), atol=1e-9
    )


@pytest.mark.kitti
def test_real_kitti_map_overlays_the_reference_scan(kitti_root: Path):
    reader = KittiOdometryReader(kitti_root, "00")
    k = 20
    frames = local_map_frames(k, range(41), 20, 10, "skip")
    assert frames == [f for f in range(0, 31) if f != k]
    local = build_local_map(
        k,
        {j: reader.scan(j).points_velo for j in frames},
        {j: reader.pose(j) for j in range(31)},
        frames,
        LocalMapConfig(map_voxel_m=0.3, normal_radius_m=1.0, normal_max_nn=30),
    )
    scan = voxel_down_sample(reader.scan(k).points_velo, 0.1)
    # Off the ground (the sensor is 1.73 m up): the road hides motion along itself.
    scan = scan[scan[:, 2] > -1.0]
    tree = cKDTree(local.points)

    def plane_m(T: np.ndarray) -> float:
        """75th percentile point-to-plane distance of the moved scan to its nearest map point."""
        q = scan @ T[:3, :3].T + T[:3, 3]
        _, idx = tree.query(q)
        d = np.abs(np.einsum("ij,ij->i", local.normals[idx], q - local.points[idx]))
        return float(np.percentile(d, 75))

    d_k = plane_m(np.eye(4))
    # The same scan in world coordinates (as a map left in the world frame would need) and the
    # scan moved by one frame's motion both overlay far worse than scan k's own frame.
    d_world = plane_m(reader.pose(k))
    d_next = plane_m(se3_inv(reader.pose(k)) @ reader.pose(k + 1))
    # Measured: 0.07 m against 0.33 m (next frame's pose) and 1.3 m (world coordinates).
    assert d_k < 0.1, d_k
    assert d_k < 0.5 * d_next and d_k < 0.2 * d_world, (d_k, d_next, d_world)


def test_isolated_map_points_are_counted_as_default_normals():
    _, T_world_velo, scans = _world_and_scans()
    before = build_local_map(
        2,
        scans,
        T_world_velo,
        [0, 1, 3, 4],
        LocalMapConfig(map_voxel_m=0.5, normal_radius_m=1.0, normal_max_nn=20),
    )
    scans = dict(scans)
    # Two lone points far from every surface (and 3 m from each other): no plane fits there.
    T_velo_world = se3_inv(T_world_velo[1])
    lone = np.array([[510.0, -210.0, 30.0], [510.0, -207.0, 30.0]])
    scans[1] = np.vstack([scans[1], lone @ T_velo_world[:3, :3].T + T_velo_world[:3, 3]])
    local = build_local_map(
        2,
        scans,
        T_world_velo,
        [0, 1, 3, 4],
        LocalMapConfig(map_voxel_m=0.5, normal_radius_m=1.0, normal_max_nn=20),
    )
    assert local.n_default_normals == before.n_default_normals + 2
    T_k_world = se3_inv(T_world_velo[2])
    idx = cKDTree(local.points).query(lone @ T_k_world[:3, :3].T + T_k_world[:3, 3])[1]
    # Open3D's default normal, +z, flipped towards the sensor: exactly vertical.
    np.testing.assert_allclose(np.abs(local.normals[idx, 2]), 1.0)


def test_builder_memory_is_one_window_and_each_scan_is_read_once(sim_root: Path):
    # Over a shard in frame order the builder holds at most one local map's scans (n_prev +
    # n_next + the frame), and reads each scan once; out of order it reads again, same problem.
    from neucov.generation import ProblemBuilder
    from neucov.generation.localmap import LocalMapConfig

    reader = KittiOdometryReader(sim_root, "00")
    reads: list[int] = []
    read_scan = reader.scan
    reader.scan = lambda f: reads.append(f) or read_scan(f)
    settings = LocalMapConfig(n_prev=3, n_next=2, scan_voxel_m=0.5, edge_policy="partial")
    builder = ProblemBuilder(reader, settings, seed=0)
    frames = [f for f in reader.frames if reader.has_scan(f)]
    first = builder.build(frames[0]).problem.scan_points
    for f in frames[1:]:
        builder.build(f)
        assert len(builder.points) <= 3 + 2 + 1
    assert sorted(reads) == frames
    np.testing.assert_array_equal(builder.build(frames[0]).problem.scan_points, first)
    assert reads.count(frames[0]) == 2


def test_map_draws_of_a_frame_share_one_reduction_of_its_scan(sim_root: Path, monkeypatch):
    # Every map draw of a frame registers the same reduced scan, so it is reduced once per frame;
    # the maps differ, and the reduction equals a fresh builder's.
    from neucov.generation import ProblemBuilder, localmap
    from neucov.generation.localmap import LocalMapConfig

    settings = LocalMapConfig(
        n_prev=3, n_next=2, scan_voxel_m=0.5, edge_policy="partial", pose_noise_m=0.01,
        map_draws=3,
    )  # fmt: skip
    reader = KittiOdometryReader(sim_root, "00")
    calls: list[int] = []
    reduce = localmap.voxel_down_sample
    monkeypatch.setattr(
        localmap, "voxel_down_sample", lambda p, v: calls.append(len(p)) or reduce(p, v)
    )
    builder = ProblemBuilder(reader, settings, seed=0)
    frame = reader.frames[5]
    draws = [builder.build(frame, d).problem for d in range(3)]
    assert len(calls) == 1
    for p in draws[1:]:
        np.testing.assert_array_equal(p.scan_points, draws[0].scan_points)
        assert not np.array_equal(p.map_points, draws[0].map_points)
    builder.build(reader.frames[6])
    assert len(calls) == 2
    fresh = ProblemBuilder(reader, settings, seed=0).build(frame, 2).problem
    np.testing.assert_array_equal(fresh.scan_points, draws[0].scan_points)
    np.testing.assert_array_equal(fresh.map_points, draws[2].map_points)
