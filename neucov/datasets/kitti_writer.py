"""Write sequences in the KITTI odometry layout, so simulated data reads like real KITTI.

Layout under a dataset root::

    root/sequences/XX/velodyne/NNNNNN.bin   float32 (x, y, z, reflectance), LiDAR frame
    root/sequences/XX/labels/NNNNNN.label   uint32: semantic id (low 16 bits), instance (high 16)
    root/sequences/XX/calib.txt             P0..P3 and Tr (velo -> cam0), 3x4 row-major
    root/sequences/XX/times.txt             seconds, one line per frame
    root/poses/XX.txt                       T_world_cam0, 12 floats per line (3x4 row-major)

OXTS records follow the KITTI raw layout (``folder/oxts/{data,timestamps.txt,dataformat.txt}``).
Every file is written to a temporary name in its folder and renamed, so a reader never sees a
half-written file.
"""

from __future__ import annotations

import os
import tempfile
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from neucov.datasets.oxts import OXTS_DESCRIPTIONS, OXTS_FIELDS
from neucov.datasets.reader import check_sequence_name

KITTI_TR_SEQ00 = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
"""(4, 4) T_cam0_velo (KITTI's ``Tr``) of odometry sequence 00, copied from its calib.txt."""
KITTI_TR_SEQ00.setflags(write=False)


def _projection(fx: float, cx: float, fy: float, cy: float, t: tuple[float, float, float]):
    P = np.array([[fx, 0.0, cx, t[0]], [0.0, fy, cy, t[1]], [0.0, 0.0, 1.0, t[2]]])
    P.setflags(write=False)
    return P


_F, _CX, _CY = 7.188560000000e02, 6.071928000000e02, 1.852157000000e02
KITTI_P_SEQ00: dict[str, np.ndarray] = {
    "P0": _projection(_F, _CX, _F, _CY, (0.0, 0.0, 0.0)),
    "P1": _projection(_F, _CX, _F, _CY, (-3.861448000000e02, 0.0, 0.0)),
    "P2": _projection(_F, _CX, _F, _CY, (4.538225000000e01, -1.130887000000e-01, 3.779761e-03)),
    "P3": _projection(_F, _CX, _F, _CY, (-3.372877000000e02, 2.369057000000e00, 4.915215e-03)),
}
"""Camera projection matrices P0..P3 (3, 4) of odometry sequence 00, from its calib.txt."""

# Arbitrary but fixed: timestamps.txt needs calendar times, the reader only keeps differences.
_OXTS_EPOCH = datetime(2011, 9, 26, 0, 0, 0)


def atomic_write(path: Path, data: bytes | str) -> Path:
    """Write ``data`` to a temporary file next to ``path``, then rename it onto ``path``, so a
    reader (or a killed writer) never leaves half a file."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _sequence_dir(root: str | Path, sequence: str | int) -> Path:
    return Path(root) / "sequences" / _sequence_name(sequence)


def _sequence_name(sequence: str | int) -> str:
    return check_sequence_name(sequence)


def _check_shape(name: str, array: np.ndarray, shape: tuple[int | None, ...]) -> None:
    ok = array.ndim == len(shape) and all(
        s is None or s == a for s, a in zip(shape, array.shape, strict=True)
    )
    if not ok:
        expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {expected}, got {array.shape}")


def _numbers(values: np.ndarray) -> str:
    # repr gives the shortest text that reads back as the same float64: lossless and readable.
    return " ".join(repr(float(v)) for v in values)


def _rows_text(rows: np.ndarray) -> bytes:
    return "".join(_numbers(row) + "\n" for row in rows).encode()


def write_scan(
    root: str | Path,
    sequence: str | int,
    frame: int,
    points_velo: np.ndarray,
    reflectance: np.ndarray,
) -> Path:
    """Write one scan as ``velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance).

    Parameters
    ----------
    points_velo : (N, 3) metres, LiDAR frame.
    reflectance : (N,) in [0, 1].

    Returns
    -------
    The path of the written file.
    """
    points_velo = np.asarray(points_velo, dtype=np.float64)
    reflectance = np.asarray(reflectance, dtype=np.float64)
    _check_shape("points_velo", points_velo, (None, 3))
    _check_shape("reflectance", reflectance, (len(points_velo),))
    xyzr = np.column_stack([points_velo, reflectance]).astype("<f4")
    path = _sequence_dir(root, sequence) / "velodyne" / f"{frame:06d}.bin"
    return atomic_write(path, xyzr.tobytes())


def write_labels(
    root: str | Path,
    sequence: str | int,
    frame: int,
    semantic: np.ndarray,
    instance: np.ndarray,
) -> Path:
    """Write SemanticKITTI labels as ``labels/NNNNNN.label`` (uint32, instance << 16 | semantic).

    Parameters
    ----------
    semantic : (N,) uint16 class ids, one per point of the scan, in scan order.
    instance : (N,) uint16 instance ids.
    """
    semantic = np.asarray(semantic)
    instance = np.asarray(instance)
    _check_shape("semantic", semantic, (None,))
    _check_shape("instance", instance, (len(semantic),))
    for name, values in (("semantic", semantic), ("instance", instance)):
        if values.size and (values.min() < 0 or values.max() > 0xFFFF):
            raise ValueError(
                f"{name} ids must fit in uint16, got range {values.min()}..{values.max()}"
            )
    packed = (instance.astype(np.uint32) << 16) | semantic.astype(np.uint32)
    path = _sequence_dir(root, sequence) / "labels" / f"{frame:06d}.label"
    return atomic_write(path, packed.astype("<u4").tobytes())


def write_calib(
    root: str | Path,
    sequence: str | int,
    T_cam0_velo: np.ndarray,
    P: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write ``calib.txt`` with P0..P3 and Tr lines (each 3x4 row-major).

    Parameters
    ----------
    T_cam0_velo : (4, 4) LiDAR-to-cam0 transform, written as ``Tr``.
    P : projection matrices (3, 4) keyed "P0".."P3"; default KITTI sequence 00's.
    """
    T_cam0_velo = np.asarray(T_cam0_velo, dtype=np.float64)
    _check_shape("T_cam0_velo", T_cam0_velo, (4, 4))
    P = KITTI_P_SEQ00 if P is None else P
    lines = []
    for key in sorted(P):
        matrix = np.asarray(P[key], dtype=np.float64)
        _check_shape(f"P[{key!r}]", matrix, (3, 4))
        lines.append(f"{key}: {_numbers(matrix.ravel())}")
    lines.append(f"Tr: {_numbers(T_cam0_velo[:3].ravel())}")
    path = _sequence_dir(root, sequence) / "calib.txt"
    return atomic_write(path, ("\n".join(lines) + "\n").encode())


def write_times(root: str | Path, sequence: str | int, times_s: np.ndarray) -> Path:
    """Write ``times.txt``: (F,) seconds, one line per frame."""
    times_s = np.asarray(times_s, dtype=np.float64)
    _check_shape("times_s", times_s, (None,))
    path = _sequence_dir(root, sequence) / "times.txt"
    return atomic_write(path, _rows_text(times_s[:, None]))


def write_poses(root: str | Path, sequence: str | int, T_world_cam0: np.ndarray) -> Path:
    """Write ``poses/XX.txt``: (F, 4, 4) T_world_cam0 as 12 floats per line (3x4 row-major)."""
    T_world_cam0 = np.asarray(T_world_cam0, dtype=np.float64)
    _check_shape("T_world_cam0", T_world_cam0, (None, 4, 4))
    path = Path(root) / "poses" / f"{_sequence_name(sequence)}.txt"
    return atomic_write(path, _rows_text(T_world_cam0[:, :3, :].reshape(-1, 12)))


def write_poses_velo(
    root: str | Path,
    sequence: str | int,
    T_world_velo: np.ndarray,
    T_cam0_velo: np.ndarray,
) -> Path:
    """Write LiDAR poses as KITTI camera poses: T_world_cam0 = Tr @ T_world_velo @ Tr^-1.

    The reader's Tr^-1 @ T_world_cam0 @ Tr then gives T_world_velo back.

    Parameters
    ----------
    T_world_velo : (F, 4, 4) LiDAR poses.
    T_cam0_velo : (4, 4) the sequence's ``Tr`` (as written by :func:`write_calib`).
    """
    T_world_velo = np.asarray(T_world_velo, dtype=np.float64)
    Tr = np.asarray(T_cam0_velo, dtype=np.float64)
    _check_shape("T_world_velo", T_world_velo, (None, 4, 4))
    _check_shape("T_cam0_velo", Tr, (4, 4))
    T_world_cam0 = Tr @ T_world_velo @ np.linalg.inv(Tr)
    return write_poses(root, sequence, T_world_cam0)


def write_oxts(
    folder: str | Path,
    times_s: np.ndarray,
    records: np.ndarray,
    *,
    start: datetime = _OXTS_EPOCH,
) -> Path:
    """Write OXTS records in the KITTI raw layout under ``folder/oxts``.

    Writes ``data/NNNNNNNNNN.txt`` (30 space-separated fields each, in the order of
    :data:`neucov.datasets.oxts.OXTS_FIELDS`), ``timestamps.txt`` (calendar times ``start +
    times_s`` with nanoseconds) and ``dataformat.txt`` (the 30 field names).

    Parameters
    ----------
    folder : the raw drive folder (the simulator passes the sequence folder).
    times_s : (F,) seconds; the reader returns them relative to the first.
    records : (F, 30) OXTS fields (degrees for lat/lon, radians, m/s, m/s^2, rad/s).

    Returns
    -------
    The ``folder/oxts`` path.
    """
    times_s = np.asarray(times_s, dtype=np.float64)
    records = np.asarray(records, dtype=np.float64)
    _check_shape("times_s", times_s, (None,))
    _check_shape("records", records, (len(times_s), len(OXTS_FIELDS)))
    if not np.all(np.isfinite(times_s)):
        raise ValueError("times_s must be finite")
    oxts = Path(folder) / "oxts"
    for index, row in enumerate(records):
        atomic_write(oxts / "data" / f"{index:010d}.txt", _rows_text(row[None]))
    stamps = []
    for t in times_s:
        whole_s, ns = divmod(round(float(t) * 1e9), 1_000_000_000)
        moment = start + timedelta(seconds=whole_s)
        stamps.append(f"{moment:%Y-%m-%d %H:%M:%S}.{ns:09d}\n")
    atomic_write(oxts / "timestamps.txt", "".join(stamps).encode())
    described = (f"{name}: {OXTS_DESCRIPTIONS[name]}\n" for name in OXTS_FIELDS)
    atomic_write(oxts / "dataformat.txt", "".join(described).encode())
    return oxts
