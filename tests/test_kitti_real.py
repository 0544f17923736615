"""KittiOdometryReader on the real KITTI sample (../shared/kitti), checked against plain numpy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from neucov.datasets import ODOMETRY_TO_RAW, KittiOdometryReader, open_sequence
from neucov.datasets.kitti_writer import (
    KITTI_P_SEQ00,
    KITTI_TR_SEQ00,
    write_calib,
    write_poses_velo,
    write_scan,
    write_times,
)
from neucov.errors import MissingScanError

pytestmark = pytest.mark.kitti


def _plain_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        key, values = line.split(":")
        out[key] = np.array([float(v) for v in values.split()]).reshape(3, 4)
    return out


def _to_4x4(T34: np.ndarray) -> np.ndarray:
    return np.vstack([T34, [0.0, 0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def reader(kitti_root: Path) -> KittiOdometryReader:
    return KittiOdometryReader(kitti_root, "00")


def test_frame0_point_count_matches_file_size(reader, kitti_root):
    scan = reader.scan(0)
    raw = np.fromfile(kitti_root / "sequences/00/velodyne/000000.bin", dtype=np.float32)
    assert len(scan) == 124_668 == raw.size // 4
    assert scan.points_velo.dtype == np.float64 and scan.points_velo.shape == (124_668, 3)
    np.testing.assert_array_equal(scan.points_velo, raw.reshape(-1, 4)[:, :3])
    assert scan.n_dropped_nonfinite == 0
    assert scan.reflectance.min() >= 0.0 and scan.reflectance.max() <= 1.0


def test_lidar_poses_equal_tr_inverse_p_tr(reader, kitti_root):
    Tr = _to_4x4(_plain_calib(kitti_root / "sequences/00/calib.txt")["Tr"])
    P = np.loadtxt(kitti_root / "poses/00.txt")
    for frame in range(41):
        expected = np.linalg.inv(Tr) @ _to_4x4(P[frame].reshape(3, 4)) @ Tr
        np.testing.assert_allclose(reader.pose(frame), expected, atol=1e-12)
    np.testing.assert_allclose(reader.pose(0), np.eye(4), atol=1e-6)


def test_ground_truth_aligns_consecutive_scans(reader):
    target = reader.scan(20).points_velo
    source = reader.scan(21).points_velo[::10]
    T_20_21 = np.linalg.inv(reader.pose(20)) @ reader.pose(21)
    tree = cKDTree(target)

    def nn_m(T: np.ndarray, points: np.ndarray) -> np.ndarray:
        return tree.query(points @ T[:3, :3].T + T[:3, 3])[0]

    assert np.median(nn_m(T_20_21, source)) < np.median(nn_m(np.eye(4), source))
    # Near the sensor the dense ground rings hide a 0.9 m motion; beyond 10 m they do not, and
    # the ground truth must beat both no motion and the motion applied the wrong way round.
    far = source[np.linalg.norm(source, axis=1) > 10.0]
    d_truth = np.median(nn_m(T_20_21, far))
    assert d_truth < 0.5 * np.median(nn_m(np.eye(4), far))
    assert d_truth < 0.5 * np.median(nn_m(np.linalg.inv(T_20_21), far))


def test_poses_cover_more_frames_than_scans(reader, kitti_root):
    assert len(reader.frames) == 4541 == len(np.loadtxt(kitti_root / "poses/00.txt"))
    assert reader.scan_frames == list(range(41))
    assert reader.has_scan(40) and not reader.has_scan(41)
    with pytest.raises(MissingScanError, match=r"000041\.bin") as info:
        reader.scan(41)
    assert info.value.frame == 41


def test_times_cover_the_scans_and_nan_after(reader, kitti_root):
    times = np.loadtxt(kitti_root / "sequences/00/times.txt")
    np.testing.assert_array_equal(reader.times_s[:41], times)
    assert np.isnan(reader.times_s[41:]).all() and reader.times_s.shape == (4541,)


def test_seq00_constants_match_calib_file(kitti_root):
    calib = _plain_calib(kitti_root / "sequences/00/calib.txt")
    np.testing.assert_array_equal(KITTI_TR_SEQ00, _to_4x4(calib["Tr"]))
    assert sorted(KITTI_P_SEQ00) == ["P0", "P1", "P2", "P3"]
    for key, P in KITTI_P_SEQ00.items():
        np.testing.assert_array_equal(P, calib[key])


def test_raw_drive_table_frame_counts_match_real_poses(kitti_root):
    for sequence, drive in ODOMETRY_TO_RAW.items():
        n_poses = len(np.loadtxt(kitti_root / "poses" / f"{sequence}.txt"))
        assert drive.last - drive.first + 1 == n_poses, sequence


def test_writer_round_trip_of_real_data(reader, tmp_path):
    scan = reader.scan(5)
    write_scan(tmp_path, "00", 0, scan.points_velo, scan.reflectance)
    write_scan(tmp_path, "00", 1, reader.scan(6).points_velo, reader.scan(6).reflectance)
    write_calib(tmp_path, "00", reader.calib.T_cam0_velo, reader.calib.P)
    write_times(tmp_path, "00", reader.times_s[:2])
    write_poses_velo(tmp_path, "00", reader.poses_world_velo[5:7], reader.calib.T_cam0_velo)
    copy = open_sequence("kitti_odometry", tmp_path, "00")
    np.testing.assert_array_equal(copy.scan(0).points_velo, scan.points_velo)
    np.testing.assert_array_equal(copy.scan(0).reflectance, scan.reflectance)
    np.testing.assert_allclose(copy.poses_world_velo, reader.poses_world_velo[5:7], atol=1e-12)
    np.testing.assert_array_equal(copy.calib.T_cam0_velo, reader.calib.T_cam0_velo)
