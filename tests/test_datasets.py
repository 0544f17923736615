"""Datasets on synthetic sequences written by kitti_writer into tmp_path: round trips, bad input."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from neucov.datasets import (
    KittiOdometryReader,
    SequenceReader,
    available_readers,
    open_sequence,
    raw_drive_folder,
    read_oxts,
    register_reader,
    registry,
)
from neucov.datasets import oxts as oxts_module
from neucov.datasets.kitti_writer import (
    KITTI_TR_SEQ00,
    write_calib,
    write_labels,
    write_oxts,
    write_poses,
    write_poses_velo,
    write_scan,
    write_times,
)
from neucov.errors import ConfigError, DataError, MissingScanError, NeucovError

N_POSES, N_SCANS, N_POINTS = 6, 4, 500


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    T[:, :3, 3] = rng.normal(scale=20.0, size=(n, 3))
    return T


def write_sequence(root: Path, rng: np.random.Generator, sequence: str = "00") -> dict:
    """A sequence with N_POSES poses, scans and labels for frames 0..N_SCANS-1."""
    T_world_velo = random_poses(rng, N_POSES)
    scans = [
        (rng.normal(scale=10.0, size=(N_POINTS, 3)), rng.uniform(size=N_POINTS))
        for _ in range(N_SCANS)
    ]
    labels = [
        (rng.integers(0, 1 << 16, N_POINTS), rng.integers(0, 1 << 16, N_POINTS))
        for _ in range(N_SCANS)
    ]
    for frame, ((points, refl), (sem, inst)) in enumerate(zip(scans, labels, strict=True)):
        write_scan(root, sequence, frame, points, refl)
        write_labels(root, sequence, frame, sem.astype(np.uint16), inst.astype(np.uint16))
    write_calib(root, sequence, KITTI_TR_SEQ00)
    times = np.cumsum(rng.uniform(0.09, 0.11, N_POSES)) - 0.1
    write_times(root, sequence, times)
    write_poses_velo(root, sequence, T_world_velo, KITTI_TR_SEQ00)
    return {"T_world_velo": T_world_velo, "scans": scans, "labels": labels, "times": times}


@pytest.fixture
def seq(tmp_path: Path) -> dict:
    data = write_sequence(tmp_path, np.random.default_rng(7))
    data["root"] = tmp_path
    data["dir"] = tmp_path / "sequences" / "00"
    return data


def oxts_records(rng: np.random.Generator, n: int) -> np.ndarray:
    records = rng.normal(size=(n, 30))
    records[:, 25:] = rng.integers(0, 10, size=(n, 5))  # navstat..orimode are integers
    return records


# ---- round trips -------------------------------------------------------------------------------


def test_scan_round_trip_is_float32_exact(seq):
    reader = KittiOdometryReader(seq["root"], "00")
    for frame, (points, refl) in enumerate(seq["scans"]):
        scan = reader.scan(frame)
        assert scan.points_velo.dtype == np.float64 and scan.points_velo.shape == (N_POINTS, 3)
        np.testing.assert_array_equal(scan.points_velo, points.astype(np.float32))
        np.testing.assert_array_equal(scan.reflectance, refl.astype(np.float32))
        assert scan.n_dropped_nonfinite == 0 and scan.frame == frame


def test_poses_file_holds_camera_poses_and_reader_returns_lidar_poses(seq):
    Tr = KITTI_TR_SEQ00
    in_file = np.loadtxt(seq["root"] / "poses" / "00.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(in_file, (Tr @ seq["T_world_velo"] @ np.linalg.inv(Tr))[:, :3])
    reader = KittiOdometryReader(seq["root"], "00")
    np.testing.assert_allclose(reader.poses_world_velo, seq["T_world_velo"], atol=1e-12)
    # Points moved by the LiDAR pose land where cam0's pose puts them, seen from velo frame 0.
    p_velo = np.array([3.0, -2.0, 1.0, 1.0])
    T_world_cam0 = np.vstack([in_file[3], [0, 0, 0, 1]])
    np.testing.assert_allclose(
        reader.pose(3) @ p_velo, np.linalg.inv(Tr) @ T_world_cam0 @ Tr @ p_velo, atol=1e-9
    )


def test_calib_and_times_round_trip_exactly(seq):
    reader = KittiOdometryReader(seq["root"], "00")
    np.testing.assert_array_equal(reader.calib.T_cam0_velo, KITTI_TR_SEQ00)
    assert sorted(reader.calib.P) == ["P0", "P1", "P2", "P3"]
    np.testing.assert_array_equal(reader.times_s, seq["times"])
    assert list(reader.frames) == list(range(N_POSES))


def test_labels_round_trip_and_bit_layout(seq):
    reader = KittiOdometryReader(seq["root"], "00")
    sem, inst = seq["labels"][1]
    labels = reader.labels(1)
    np.testing.assert_array_equal(labels.semantic, sem)
    np.testing.assert_array_equal(labels.instance, inst)
    assert labels.semantic.dtype == labels.instance.dtype == np.uint16
    raw = np.fromfile(seq["dir"] / "labels" / "000001.label", dtype=np.uint32)
    packed = [int(i) * 65536 + int(s) for s, i in zip(sem[:20], inst[:20], strict=True)]
    assert [int(v) for v in raw[:20]] == packed


def test_labels_none_without_labels_folder(tmp_path):
    write_scan(tmp_path, "01", 0, np.zeros((3, 3)), np.zeros(3))
    write_calib(tmp_path, "01", np.eye(4))
    write_times(tmp_path, "01", np.zeros(1))
    write_poses(tmp_path, "01", np.eye(4)[None])
    assert KittiOdometryReader(tmp_path, 1).labels(0) is None


def test_label_count_must_equal_point_count(seq):
    write_labels(seq["root"], "00", 2, np.zeros(N_POINTS - 1, np.uint16), np.zeros(N_POINTS - 1))
    with pytest.raises(DataError, match=rf"{N_POINTS - 1} labels but {N_POINTS} points") as info:
        KittiOdometryReader(seq["root"], "00").labels(2)
    assert info.value.frame == 2 and info.value.path.name == "000002.label"


def test_writer_is_atomic_and_leaves_no_temporary_files(seq, monkeypatch):
    leftovers = [p for p in seq["root"].rglob("*") if p.name.startswith(".")]
    assert leftovers == []

    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        write_scan(seq["root"], "00", 5, np.ones((2, 3)), np.ones(2))
    assert sorted(p.name for p in (seq["dir"] / "velodyne").iterdir()) == [
        f"{f:06d}.bin" for f in range(N_SCANS)
    ]


def test_writer_rejects_wrong_shapes(tmp_path):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        write_scan(tmp_path, "00", 0, np.zeros((4, 2)), np.zeros(4))
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        write_calib(tmp_path, "00", np.eye(3))


# ---- frames, scans and laziness ----------------------------------------------------------------


def test_frame_with_pose_but_no_scan(seq):
    reader = KittiOdometryReader(seq["root"], "00")
    assert [reader.has_scan(f) for f in reader.frames] == [True] * N_SCANS + [False] * 2
    with pytest.raises(MissingScanError, match=r"000004\.bin") as info:
        reader.scan(4)
    assert info.value.frame == 4
    with pytest.raises(DataError, match=r"frames are 0\.\.5"):
        reader.pose(N_POSES)


def test_more_scans_than_poses_is_an_error(seq):
    write_poses_velo(seq["root"], "00", seq["T_world_velo"][:3], KITTI_TR_SEQ00)
    with pytest.raises(DataError, match=r"4 scans .* only 3 poses") as info:
        KittiOdometryReader(seq["root"], "00")
    assert info.value.path.name == "00.txt"


def test_reader_is_lazy_and_reads_poses_once(seq):
    bad = seq["dir"] / "velodyne" / "000003.bin"
    bad.write_bytes(bad.read_bytes()[:-5])
    reader = KittiOdometryReader(seq["root"], "00")  # a corrupt scan does not stop construction
    (seq["root"] / "poses" / "00.txt").unlink()
    (seq["dir"] / "calib.txt").unlink()
    np.testing.assert_allclose(reader.pose(2), seq["T_world_velo"][2], atol=1e-12)
    assert len(reader.scan(0)) == N_POINTS
    with pytest.raises(DataError, match=rf"size {N_POINTS * 16 - 5} bytes") as info:
        reader.scan(3)
    assert info.value.frame == 3 and info.value.path == bad


def test_nonfinite_points_are_dropped_counted_and_logged(seq, caplog):
    points, refl = seq["scans"][0]
    points, refl = points.copy(), refl.copy()
    points[[3, 10], 1] = np.nan
    points[20, 0] = np.inf
    refl[30] = -np.inf
    write_scan(seq["root"], "00", 0, points, refl)
    reader = KittiOdometryReader(seq["root"], "00")
    with caplog.at_level(logging.WARNING, logger="neucov.datasets.kitti"):
        scan = reader.scan(0)
    keep = np.setdiff1d(np.arange(N_POINTS), [3, 10, 20, 30])
    assert scan.n_dropped_nonfinite == 4 and len(scan) == N_POINTS - 4
    np.testing.assert_array_equal(scan.points_velo, points[keep].astype(np.float32))
    assert (
        "000000.bin" in caplog.text and "frame 0" in caplog.text and "4 non-finite" in caplog.text
    )
    # Labels stay aligned with the points that were kept.
    np.testing.assert_array_equal(reader.labels(0).semantic, seq["labels"][0][0][keep])


# ---- bad input files ---------------------------------------------------------------------------


def test_poses_line_with_wrong_column_count(seq):
    path = seq["root"] / "poses" / "00.txt"
    lines = path.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"line 3 has 11 columns, expected 12") as info:
        KittiOdometryReader(seq["root"], "00")
    assert info.value.path == path


def test_missing_calib_names_its_path(seq):
    (seq["dir"] / "calib.txt").unlink()
    with pytest.raises(DataError, match="calib.txt is missing") as info:
        KittiOdometryReader(seq["root"], "00")
    assert info.value.path == seq["dir"] / "calib.txt"


def test_times_length_must_match(seq):
    times_path = seq["dir"] / "times.txt"
    write_times(seq["root"], "00", np.arange(N_POSES + 1) * 0.1)
    with pytest.raises(DataError, match=r"7 times, expected 6") as info:
        KittiOdometryReader(seq["root"], "00")
    assert info.value.path == times_path
    write_times(seq["root"], "00", np.arange(N_SCANS - 1) * 0.1)
    with pytest.raises(DataError, match=r"3 times, expected 6 .* at least 4"):
        KittiOdometryReader(seq["root"], "00")
    # An excerpt whose times cover every scan (as in the real KITTI sample) is accepted.
    write_times(seq["root"], "00", np.arange(N_SCANS) * 0.1)
    times = KittiOdometryReader(seq["root"], "00").times_s
    np.testing.assert_array_equal(times[:N_SCANS], np.arange(N_SCANS) * 0.1)
    assert np.isnan(times[N_SCANS:]).all()


# ---- OXTS --------------------------------------------------------------------------------------


def test_oxts_round_trip_and_named_fields(tmp_path):
    rng = np.random.default_rng(3)
    times = np.array([0.0, 0.103735900, 0.207338123, 1.5, 61.000000001])
    records = oxts_records(rng, len(times))
    write_oxts(tmp_path / "drive", times + 12.25, records)
    oxts = read_oxts(tmp_path / "drive")
    np.testing.assert_array_equal(oxts.fields, records)
    np.testing.assert_allclose(oxts.times_s, times, atol=1e-9)
    # timestamps.txt must be calendar times, read here by numpy's own parser.
    stamps = (tmp_path / "drive/oxts/timestamps.txt").read_text().split("\n")[:-1]
    as_ns = np.array([np.datetime64(s.replace(" ", "T"), "ns") for s in stamps])
    np.testing.assert_array_equal((as_ns - as_ns[0]).astype(np.int64), np.round(times * 1e9))
    # Field positions from the KITTI raw devkit's dataformat.txt (0-based).
    devkit = {"lat": 0, "lon": 1, "alt": 2, "roll": 3, "pitch": 4, "yaw": 5, "vf": 8, "vl": 9,
              "vu": 10, "ax": 11, "ay": 12, "az": 13, "wx": 17, "wy": 18, "wz": 19}  # fmt: skip
    for name, column in devkit.items():
        np.testing.assert_array_equal(getattr(oxts, name), records[:, column], err_msg=name)
    names = (tmp_path / "drive/oxts/dataformat.txt").read_text().splitlines()
    assert len(names) == 30 and names[11].startswith("ax:") and names[29].startswith("orimode:")


def test_oxts_bad_records(tmp_path):
    write_oxts(tmp_path, np.arange(3) * 0.1, oxts_records(np.random.default_rng(0), 3))
    record = tmp_path / "oxts/data/0000000001.txt"
    record.write_text(" ".join(record.read_text().split()[:29]))
    with pytest.raises(DataError, match="expected 30 fields, found 29") as info:
        read_oxts(tmp_path)
    assert info.value.path == record
    write_oxts(tmp_path, np.arange(4) * 0.1, oxts_records(np.random.default_rng(0), 4))
    (tmp_path / "oxts/timestamps.txt").write_text("2011-09-26 00:00:00.000000000\n")
    with pytest.raises(DataError, match="1 timestamps but 4 records"):
        read_oxts(tmp_path)


def test_imu_from_sequence_oxts_one_record_per_frame(seq):
    records = oxts_records(np.random.default_rng(1), N_POSES)
    write_oxts(seq["dir"], seq["times"], records)
    imu = KittiOdometryReader(seq["root"], "00").imu()
    np.testing.assert_array_equal(imu.accel_mps2, records[:, 11:14])
    np.testing.assert_array_equal(imu.gyro_radps, records[:, 17:20])
    np.testing.assert_array_equal(imu.frames, np.arange(N_POSES))
    np.testing.assert_allclose(imu.times_s, seq["times"], atol=1e-8)


def test_imu_at_a_higher_rate_maps_records_to_frames_by_time(seq):
    t_imu = seq["times"][0] + np.arange(0.0, seq["times"][-1] - seq["times"][0] + 0.05, 0.01)
    write_oxts(seq["dir"], t_imu, oxts_records(np.random.default_rng(2), len(t_imu)))
    imu = KittiOdometryReader(seq["root"], "00").imu()
    expected = [max(f for f, t in enumerate(seq["times"]) if t <= ti + 1e-6) for ti in t_imu]
    np.testing.assert_array_equal(imu.frames, expected)


def test_imu_none_without_oxts(seq):
    assert KittiOdometryReader(seq["root"], "00").imu() is None


def test_imu_from_raw_drive_uses_the_frame_range(tmp_path, monkeypatch):
    rng = np.random.default_rng(4)
    write_sequence(tmp_path / "odometry", rng, sequence="08")
    drive = oxts_module.RawDrive("2011_09_30", "0028", 3, 3 + N_POSES - 1)
    monkeypatch.setitem(oxts_module.ODOMETRY_TO_RAW, "08", drive)
    raw = tmp_path / "raw"
    folder = raw / "2011_09_30" / "2011_09_30_drive_0028_sync"
    records = oxts_records(rng, N_POSES + 5)
    write_oxts(folder, np.arange(N_POSES + 5) * 0.1, records)
    assert raw_drive_folder(raw, "08") == folder
    imu = KittiOdometryReader(tmp_path / "odometry", "08", oxts_root=raw).imu()
    np.testing.assert_array_equal(imu.accel_mps2, records[3 : 3 + N_POSES, 11:14])
    np.testing.assert_array_equal(imu.frames, np.arange(N_POSES))
    monkeypatch.setitem(oxts_module.ODOMETRY_TO_RAW, "08", oxts_module.RawDrive("a", "b", 3, 99))
    monkeypatch.setattr(oxts_module, "raw_drive_folder", lambda root, seq: folder)
    with pytest.raises(DataError, match=r"needs raw records 3\.\.99, the drive has 11"):
        oxts_module.read_sequence_oxts(raw, "08")


def test_raw_drive_errors(tmp_path):
    with pytest.raises(NeucovError, match="2011_09_26_drive_0067 is not publicly available"):
        raw_drive_folder(tmp_path, "03")
    with pytest.raises(DataError, match="2011_10_03_drive_0027_sync") as info:
        raw_drive_folder(tmp_path, "00")
    assert info.value.path == tmp_path / "2011_10_03" / "2011_10_03_drive_0027_sync"
    with pytest.raises(NeucovError, match="no KITTI raw drive is known for odometry sequence '11'"):
        raw_drive_folder(tmp_path, "11")


# ---- registry ----------------------------------------------------------------------------------


def test_registry_opens_kitti_by_default(seq):
    assert "kitti_odometry" in available_readers()
    reader = open_sequence("kitti_odometry", seq["root"], "00")
    assert isinstance(reader, KittiOdometryReader) and isinstance(reader, SequenceReader)
    with pytest.raises(ConfigError, match=r"unknown dataset reader 'nope'.*kitti_odometry"):
        open_sequence("nope", seq["root"], "00")


def test_registry_registration_and_kwargs(seq, monkeypatch):
    monkeypatch.setattr(registry, "_READERS", dict(registry._READERS))
    seen = {}

    def factory(root, sequence, **kwargs):
        seen.update(kwargs)
        return KittiOdometryReader(root, sequence, **kwargs)

    register_reader("sim", factory)
    reader = open_sequence("sim", seq["root"], "00", oxts_root=seq["root"])
    assert seen == {"oxts_root": seq["root"]} and reader.oxts_root == seq["root"]
    assert available_readers() == ["kitti_odometry", "sim"]
    with pytest.raises(ConfigError, match="already registered"):
        register_reader("sim", factory)
    register_reader("broken", lambda root, sequence: object())
    with pytest.raises(ConfigError, match="returned object, not a SequenceReader"):
        open_sequence("broken", seq["root"], "00")
