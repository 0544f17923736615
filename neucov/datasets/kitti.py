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

from neucov.datasets.files import file_kind, read_text, require_file
from neucov.datasets.oxts import OxtsRecords, read_oxts, read_sequence_oxts
from neucov.datasets.reader import Calib, ImuRecords, Labels, Scan, check_sequence_name
from neucov.errors import DataError, MissingScanError

logger = logging.getLogger(__name__)

_BIN_RECORD_BYTES = 16  # float32 x, y, z, reflectance
_LABEL_RECORD_BYTES = 4  # uint32
# A record stamped at a frame's time belongs to that frame despite float round-off in the times.
_FRAME_TIME_TOL_S = 1e-6


#: Largest |coordinate| a scan point may have, metres, in the LiDAR frame. Automotive LiDARs
#: see up to a few hundred metres (the HDL-64E 120 m); a point 10 km away is a corrupt record
#: (a 1e30 or a byte-shifted float), and one such point in a local map makes Open3D's KD-tree
#: and voxel grid fail for every frame of its window.
MAX_ABS_COORD_M = 1e4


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
    require_file(path, "calib.txt")
    matrices: dict[str, np.ndarray] = {}
    for line_no, line in enumerate(read_text(path).splitlines(), 1):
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


#: How far a pose's rotation may be from orthonormal (max |R R^T - I| and |det R - 1|). KITTI's
#: ground truth is written with 7 significant digits: its worst pose over sequences 00-10 is
#: 2.7e-7 off, so 1e-6 passes every real pose and refuses a scaled or sheared one.
RIGID_TOL = 1e-6
#: Largest |translation| of a pose, metres: ECEF and UTM coordinates are below 1e7 m; a pose
#: beyond it (1e300, a byte-shifted value) would put its scans' points where no grid reaches.
MAX_ABS_TRANSLATION_M = 1e7


def read_poses(path: str | Path) -> np.ndarray:
    """Parse a KITTI poses file into (F, 4, 4) T_world_cam0 (12 floats per line, 3x4 row-major;
    16 floats, a full 4x4 row-major matrix, are read too).

    Raises
    ------
    DataError : the file is missing or not a regular file, a line does not hold 12 numbers (line
        number and count given), a value is not a number or not finite, a translation is
        beyond MAX_ABS_TRANSLATION_M, or a pose is not rigid (rotation not orthonormal within
        RIGID_TOL, det R not +1, last row not 0 0 0 1): the message names the line and frame.
    """
    path = Path(path)
    require_file(path, "poses file")
    rows, line_nos = [], []
    for line_no, line in enumerate(read_text(path).splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) not in (12, 16):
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
        if len(fields) == 16:
            if values[12:] != [0.0, 0.0, 0.0, 1.0]:
                raise DataError(
                    f"line {line_no}: the last row of the pose is {values[12:]}, not [0, 0, 0, 1]",
                    path,
                    frame=len(rows),
                )
            values = values[:12]
        rows.append(values)
        line_nos.append(line_no)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    _check_rigid(T, path, line_nos)
    return T


def _check_rigid(T: np.ndarray, path: Path, line_nos: list[int]) -> None:
    """DataError naming the first line whose pose is not a rotation and a bounded translation."""
    if not len(T):
        return
    R = T[:, :3, :3]
    ortho_err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    far = np.flatnonzero(np.abs(T[:, :3, 3]).max(axis=1) > MAX_ABS_TRANSLATION_M)
    if far.size:
        i = int(far[0])
        raise DataError(
            f"line {line_nos[i]}: translation {T[i, :3, 3].tolist()} is beyond "
            f"{MAX_ABS_TRANSLATION_M:g} m; {far.size} such pose(s) in the file",
            path,
            frame=i,
        )
    bad = np.flatnonzero((ortho_err > RIGID_TOL) | (np.abs(det - 1.0) > RIGID_TOL))
    if bad.size:
        i = int(bad[0])
        raise DataError(
            f"line {line_nos[i]}: the pose is not rigid (max |R R^T - I| = {ortho_err[i]:.3g}, "
            f"det R = {det[i]:.6g}; tolerance {RIGID_TOL:g}); {bad.size} such pose(s) in the "
            "file (a scaled, sheared or mirrored pose would move every point wrongly)",
            path,
            frame=i,
        )


def read_times(path: str | Path) -> np.ndarray:
    """Parse ``times.txt`` into (F,) seconds."""
    path = Path(path)
    require_file(path, "times.txt")
    try:
        return np.array([float(s) for s in read_text(path).split()], dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"non-numeric time: {exc}", path) from exc


def _read_xyzr(path: Path, frame: int) -> np.ndarray:
    """(N, 4) float32 x, y, z, reflectance of one .bin file (a regular file: checked first)."""
    require_file(path, "the scan file", frame)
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
        self.sequence = check_sequence_name(sequence)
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
        """Raw (N, 4) float32 records and the (N,) mask of the usable ones: finite, and every
        coordinate within MAX_ABS_COORD_M. Warns with the file, frame and counts of the others;
        DataError when none is left."""
        self._check_frame(frame)
        path = self.scan_path(frame)
        if frame not in self._scan_frames or file_kind(path) == "missing":
            raise MissingScanError(f"frame has a pose but no scan file {path.name}", path, frame)
        xyzr = _read_xyzr(path, frame)
        finite = np.isfinite(xyzr).all(axis=1)
        with np.errstate(invalid="ignore"):
            in_range = (np.abs(xyzr[:, :3]) <= MAX_ABS_COORD_M).all(axis=1)
        keep = finite & in_range
        if not finite.any():
            raise DataError(
                f"the scan holds no point with finite coordinates ({len(finite)} records)",
                path,
                frame,
            )
        if not keep.any():
            raise DataError(
                f"every point of the scan ({len(keep)} records) has a coordinate beyond "
                f"{MAX_ABS_COORD_M:g} m (max |x| {np.abs(xyzr[finite, :3]).max():.3g} m)",
                path,
                frame,
            )
        n_nonfinite = int((~finite).sum())
        n_far = int((finite & ~in_range).sum())
        if n_nonfinite or n_far:
            # Dropped, not refused: a few corrupt records in a scan of 100,000 points leave the
            # scan usable, as KITTI's own readers treat them; the warning says how many.
            logger.warning(
                "%s: frame %d: dropped %d non-finite point(s) and %d beyond %g m of %d",
                path,
                frame,
                n_nonfinite,
                n_far,
                MAX_ABS_COORD_M,
                len(keep),
            )
        return xyzr, keep, path

    def scan(self, frame: int) -> Scan:
        """Read one scan; points with a NaN or inf coordinate or reflectance, or a coordinate
        beyond MAX_ABS_COORD_M, are dropped (with a warning naming the file, frame and counts).

        Returns
        -------
        Scan with points_velo (N, 3) float64 metres in the LiDAR frame and reflectance (N,).

        Raises
        ------
        MissingScanError : the frame has no scan file.
        DataError : the scan path is not a regular file (a FIFO, a device, a directory: refused
            without opening it), its size is not whole records, or no point is usable.
        """
        xyzr, keep, path = self._finite_xyzr(frame)
        n_nonfinite = int((~np.isfinite(xyzr).all(axis=1)).sum())
        n_far = int(len(keep) - keep.sum()) - n_nonfinite
        if n_nonfinite or n_far:
            xyzr = xyzr[keep]
        xyzr = xyzr.astype(np.float64)
        return Scan(
            frame=frame,
            points_velo=np.ascontiguousarray(xyzr[:, :3]),
            reflectance=np.ascontiguousarray(xyzr[:, 3]),
            n_dropped_nonfinite=n_nonfinite,
            n_dropped_out_of_range=n_far,
            path=path,
        )

    def labels(self, frame: int) -> Labels | None:
        """SemanticKITTI labels aligned with ``scan(frame).points_velo``, or None without labels/.

        The label file holds one uint32 per point of the .bin file (semantic id in the low 16 bits,
        instance in the high 16); labels of dropped points (non-finite, out of range) are dropped.

        Raises
        ------
        DataError : the sequence has labels but not for this frame, or the counts differ.
        """
        if not (self.sequence_dir / "labels").is_dir():
            return None
        xyzr, finite, scan_path = self._finite_xyzr(frame)
        path = self.label_path(frame)
        if file_kind(path) == "missing":
            raise DataError(
                "the sequence has labels/ but no label file for this frame", path, frame
            )
        require_file(path, "the label file", frame)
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
