"""KITTI odometry reader (with SemanticKITTI labels and KITTI raw OXTS), lazy per scan.

Layout: ``root/sequences/XX/{velodyne/NNNNNN.bin, labels/NNNNNN.label, calib.txt, times.txt}`` and
``root/poses/XX.txt``. Ground truth is T_world_cam0; the reader returns LiDAR poses
T_world_velo = Tr^-1 @ T_world_cam0 @ Tr, with Tr = T_cam0_velo from calib.txt. Simulated
sequences are written in the same layout (neucov.datasets.kitti_writer) and read by this reader.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from neucov.datasets.oxts import OxtsRecords, read_oxts, read_sequence_oxts
from neucov.datasets.reader import Calib, ImuRecords, Labels, Scan
from neucov.errors import DataError, MissingScanError

logger = logging.getLogger(__name__)

_BIN_RECORD_BYTES = 16  # float32 x, y, z, reflectance
_LABEL_RECORD_BYTES = 4  # uint32
# A record stamped at a frame's time belongs to that frame despite float round-off in the times.
_FRAME_TIME_TOL_S = 1e-6


def _as_4x4(values: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :] = values.reshape(3, 4)
    return T


def read_calib(path: str | Path) -> Calib:
    """Parse a KITTI odometry ``calib.txt`` (``KEY: 12 floats`` lines: P0..P3 and Tr).

    Raises
    ------
    DataError : the file is missing, has no Tr line, or a line does not hold 12 numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("calib.txt is missing", path)
    matrices: dict[str, np.ndarray] = {}
    for line_no, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        try:
            values = np.array(rest.split(), dtype=np.float64)
        except ValueError as exc:
            raise DataError(f"line {line_no} ({key.strip()}): {exc}", path) from exc
        if not sep or values.size != 12:
            raise DataError(f"line {line_no}: expected 'KEY: 12 numbers', got {line!r}", path)
        matrices[key.strip()] = values.reshape(3, 4)
    if "Tr" not in matrices:
        raise DataError(f"no Tr (velodyne -> cam0) line; found {sorted(matrices)}", path)
    P = {key: m for key, m in matrices.items() if key.startswith("P")}
    T_cam0_velo = _as_4x4(matrices["Tr"])
    if not np.isfinite(T_cam0_velo).all():
        raise DataError(f"Tr (velodyne -> cam0) has non-finite values: {matrices['Tr']}", path)
    # Tr must be a rigid transform; a singular or scaled one would make Tr^-1 meaningless.
    R = T_cam0_velo[:3, :3]
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > 1e-3 or not np.allclose(R @ R.T, np.eye(3), atol=1e-3):
        raise DataError(
            f"Tr (velodyne -> cam0) is not a rotation and translation: det(R) = {det:.6g}, "
            f"Tr = {matrices['Tr'].ravel().tolist()}",
            path,
        )
    return Calib(T_cam0_velo=T_cam0_velo, P=P)


def read_poses(path: str | Path) -> np.ndarray:
    """Parse a KITTI poses file into (F, 4, 4) T_world_cam0 (12 floats per line, 3x4 row-major).

    Raises
    ------
    DataError : the file is missing, a line does not hold 12 numbers (line number and count
        given), or a value is not a number.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError("poses file is missing", path)
    rows = []
    for line_no, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 12:
            raise DataError(f"line {line_no} has {len(fields)} columns, expected 12", path)
        try:
            values = [float(v) for v in fields]
        except ValueError as exc:
            raise DataError(f"line {line_no}: {exc}", path) from exc
        if not np.isfinite(values).all():
            # Line n holds the pose of frame n - 1 (blank lines aside, which KITTI files lack).
            raise DataError(
                f"line {line_no}: non-finite pose value(s) {line.strip()!r}",
                path,
                frame=len(rows),
            )
        rows.append(values)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return T


def read_times(path: str | Path) -> np.ndarray:
    """Parse ``times.txt`` into (F,) seconds."""
    path = Path(path)
    if not path.is_file():
        raise DataError("times.txt is missing", path)
    try:
        return np.array([float(s) for s in path.read_text().split()], dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"non-numeric time: {exc}", path) from exc


def _read_xyzr(path: Path, frame: int) -> np.ndarray:
    """(N, 4) float32 x, y, z, reflectance of one .bin file."""
    size = path.stat().st_size
    if size % _BIN_RECORD_BYTES:
        raise DataError(
            f"size {size} bytes is not a multiple of {_BIN_RECORD_BYTES} (float32 x, y, z, r)",
            path,
            frame,
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)


class KittiOdometryReader:
    """One KITTI odometry sequence (real or simulated), read lazily.

    Poses, calibration and times are read once, at construction; scans and labels are read on
    request. Frames are those with a pose (0..F-1); a frame may lack a scan (the real sample
    has 4541 poses and 41 scans).

    Parameters
    ----------
    root : dataset root holding ``sequences/`` and ``poses/``.
    sequence : "00".."21" or a simulated sequence name; an int is zero-padded to two digits.
    oxts_root : optional KITTI raw root (``<date>/<date>_drive_<nnnn>_sync/oxts``) for ``imu()``.

    Raises
    ------
    DataError : missing calib.txt or poses file, a malformed poses line, more scans than poses,
        or a times.txt that neither has one line per pose nor covers every scan.
    """

    def __init__(
        self, root: str | Path, sequence: str | int, *, oxts_root: str | Path | None = None
    ):
        self.root = Path(root)
        self.sequence = f"{sequence:02d}" if isinstance(sequence, int) else str(sequence)
        self.oxts_root = None if oxts_root is None else Path(oxts_root)
        self.sequence_dir = self.root / "sequences" / self.sequence
        self.poses_path = self.root / "poses" / f"{self.sequence}.txt"
        self.calib = read_calib(self.sequence_dir / "calib.txt")
        Tr = self.calib.T_cam0_velo
        T_world_cam0 = read_poses(self.poses_path)
        self._poses_world_velo = np.linalg.inv(Tr) @ T_world_cam0 @ Tr
        self._poses_world_velo.setflags(write=False)
        n_poses = len(self._poses_world_velo)
        self._scan_frames = self._list_frames(self.sequence_dir / "velodyne", ".bin")
        if len(self._scan_frames) > n_poses or (
            self._scan_frames and max(self._scan_frames) >= n_poses
        ):
            raise DataError(
                f"{len(self._scan_frames)} scans (last frame {max(self._scan_frames)}) but only "
                f"{n_poses} poses in this file",
                self.poses_path,
            )
        self._times_s = self._aligned_times(n_poses)

    @staticmethod
    def _list_frames(folder: Path, suffix: str) -> frozenset[int]:
        if not folder.is_dir():
            return frozenset()
        return frozenset(
            int(p.stem) for p in folder.iterdir() if p.suffix == suffix and p.stem.isdigit()
        )

    def _aligned_times(self, n_poses: int) -> np.ndarray:
        """(F,) times; NaN past the end of a times.txt that covers only the scans of an excerpt."""
        path = self.sequence_dir / "times.txt"
        times = read_times(path)
        n_needed = max(self._scan_frames) + 1 if self._scan_frames else n_poses
        if not n_needed <= len(times) <= n_poses:
            raise DataError(
                f"{len(times)} times, expected {n_poses} (one per pose) or at least {n_needed} "
                "(one per frame up to the last scan)",
                path,
            )
        aligned = np.full(n_poses, np.nan)
        aligned[: len(times)] = times
        aligned.setflags(write=False)
        return aligned

    def __repr__(self) -> str:
        return (
            f"KittiOdometryReader(root={str(self.root)!r}, sequence={self.sequence!r}, "
            f"frames={len(self)}, scans={len(self._scan_frames)})"
        )

    def __len__(self) -> int:
        return len(self._poses_world_velo)

    @property
    def frames(self) -> Sequence[int]:
        """Frames that have a pose: range(F)."""
        return range(len(self))

    @property
    def scan_frames(self) -> list[int]:
        """Frames that have a scan file, ascending."""
        return sorted(self._scan_frames)

    @property
    def times_s(self) -> np.ndarray:
        """(F,) seconds from times.txt; NaN for frames past its end (truncated excerpts only)."""
        return self._times_s

    @property
    def poses_world_velo(self) -> np.ndarray:
        """(F, 4, 4) T_world_velo, read-only."""
        return self._poses_world_velo

    def _check_frame(self, frame: int) -> None:
        if not 0 <= frame < len(self):
            raise DataError(f"no pose: frames are 0..{len(self) - 1}", self.poses_path, frame)

    def pose(self, frame: int) -> np.ndarray:
        """(4, 4) T_world_velo of ``frame``."""
        self._check_frame(frame)
        return self._poses_world_velo[frame].copy()

    def scan_path(self, frame: int) -> Path:
        return self.sequence_dir / "velodyne" / f"{frame:06d}.bin"

    def label_path(self, frame: int) -> Path:
        return self.sequence_dir / "labels" / f"{frame:06d}.label"

    def has_scan(self, frame: int) -> bool:
        return frame in self._scan_frames

    def _finite_xyzr(self, frame: int) -> tuple[np.ndarray, np.ndarray, Path]:
        """Raw (N, 4) float32 records and the (N,) mask of fully finite ones."""
        self._check_frame(frame)
        path = self.scan_path(frame)
        if frame not in self._scan_frames or not path.is_file():
            raise MissingScanError(f"frame has a pose but no scan file {path.name}", path, frame)
        xyzr = _read_xyzr(path, frame)
        return xyzr, np.isfinite(xyzr).all(axis=1), path

    def scan(self, frame: int) -> Scan:
        """Read one scan; points with a NaN or inf coordinate or reflectance are dropped.

        Returns
        -------
        Scan with points_velo (N, 3) float64 metres in the LiDAR frame and reflectance (N,).
        """
        xyzr, finite, path = self._finite_xyzr(frame)
        if not finite.any():
            raise DataError(
                f"the scan holds no point with finite coordinates ({len(finite)} records)",
                path,
                frame,
            )
        n_dropped = int(len(finite) - finite.sum())
        if n_dropped:
            logger.warning("%s: frame %d: dropped %d non-finite points", path, frame, n_dropped)
            xyzr = xyzr[finite]
        xyzr = xyzr.astype(np.float64)
        return Scan(
            frame=frame,
            points_velo=np.ascontiguousarray(xyzr[:, :3]),
            reflectance=np.ascontiguousarray(xyzr[:, 3]),
            n_dropped_nonfinite=n_dropped,
            path=path,
        )

    def labels(self, frame: int) -> Labels | None:
        """SemanticKITTI labels aligned with ``scan(frame).points_velo``, or None without labels/.

        The label file holds one uint32 per point of the .bin file (semantic id in the low 16 bits,
        instance in the high 16); labels of dropped non-finite points are dropped too.

        Raises
        ------
        DataError : the sequence has labels but not for this frame, or the counts differ.
        """
        if not (self.sequence_dir / "labels").is_dir():
            return None
        xyzr, finite, scan_path = self._finite_xyzr(frame)
        path = self.label_path(frame)
        if not path.is_file():
            raise DataError(
                "the sequence has labels/ but no label file for this frame", path, frame
            )
        size = path.stat().st_size
        if size % _LABEL_RECORD_BYTES:
            raise DataError(f"size {size} bytes is not a multiple of 4 (uint32)", path, frame)
        raw = np.fromfile(path, dtype="<u4")
        if len(raw) != len(xyzr):
            raise DataError(
                f"{len(raw)} labels but {len(xyzr)} points in {scan_path.name}", path, frame
            )
        raw = raw[finite]
        return Labels(
            frame=frame,
            semantic=(raw & 0xFFFF).astype(np.uint16),
            instance=(raw >> 16).astype(np.uint16),
        )

    def oxts(self) -> OxtsRecords | None:
        """Full OXTS records: the sequence's own ``oxts/`` first, else the raw drive, else None."""
        if (self.sequence_dir / "oxts").is_dir():
            return read_oxts(self.sequence_dir)
        if self.oxts_root is not None:
            return read_sequence_oxts(self.oxts_root, self.sequence)
        return None

    def imu(self) -> ImuRecords | None:
        """IMU records (OXTS ax, ay, az and wx, wy, wz, vehicle frame), or None when none exist.

        Records are assigned to odometry frames one to one when there is one per frame; otherwise
        (a higher-rate simulated IMU) record i belongs to the last frame whose time is <= its time,
        with the OXTS times taken relative to the sequence's first time.
        """
        records = self.oxts()
        if records is None:
            return None
        times_s = records.times_s - records.times_s[0] + np.nan_to_num(self._times_s[0])
        if len(records) == len(self):
            frames = np.arange(len(records))
        else:
            timed = self._times_s[np.isfinite(self._times_s)]
            frames = np.clip(
                np.searchsorted(timed, times_s + _FRAME_TIME_TOL_S, side="right") - 1, 0, None
            )
        return ImuRecords(
            times_s=times_s,
            accel_mps2=records.accel_mps2.copy(),
            gyro_radps=records.gyro_radps.copy(),
            frames=frames,
            # The simulator leaves sim_info.json beside its OXTS records.
            source="simulated" if (self.sequence_dir / "sim_info.json").is_file() else "oxts",
        )
