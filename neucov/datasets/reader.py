"""The one protocol every sequence reader implements, so simulated and real data read the same way.

Frames: points of a scan are in the LiDAR frame ("velo"); poses are T_world_velo, the LiDAR pose
relative to the first LiDAR frame of the sequence (KITTI convention after converting from cam0).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from neucov.errors import ConfigError

#: What a sequence name may hold: it becomes a folder (sequences/NAME) and a file (poses/NAME.txt)
#: under the dataset root, so no path separator, no "..", nothing a shell or URL would mangle.
SEQUENCE_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")


def check_sequence_name(sequence: str | int) -> str:
    """The sequence name as a string ("00" for 0), or ConfigError for a name that is not a plain
    name (``[A-Za-z0-9_-]{1,64}``): a path such as ``/abs/path`` or ``../../x`` would read or
    write outside the dataset."""
    name = f"{sequence:02d}" if isinstance(sequence, int) else str(sequence)
    if not SEQUENCE_NAME.fullmatch(name):
        raise ConfigError(
            f"sequence name {name!r}: expected letters, digits, '_' or '-' (1-64 characters), "
            "e.g. 00; a sequence is a name inside the dataset, not a path"
        )
    return name


@dataclass(frozen=True)
class Calib:
    """KITTI odometry calibration.

    T_cam0_velo : (4, 4) the LiDAR-to-left-camera transform (KITTI's ``Tr``).
    P : camera projection matrices P0..P3, each (3, 4), keyed "P0".."P3".
    """

    T_cam0_velo: np.ndarray
    P: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class Scan:
    """One LiDAR scan.

    points_velo : (N, 3) float64, metres, LiDAR frame.
    reflectance : (N,) float64 in [0, 1].
    n_dropped_nonfinite : points dropped because a coordinate or the reflectance was NaN or inf.
    n_dropped_out_of_range : finite points dropped because a coordinate was beyond the reader's
        bound (neucov.datasets.kitti.MAX_ABS_COORD_M for KITTI files).
    """

    frame: int
    points_velo: np.ndarray
    reflectance: np.ndarray
    n_dropped_nonfinite: int = 0
    n_dropped_out_of_range: int = 0
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.points_velo)


@dataclass(frozen=True)
class Labels:
    """SemanticKITTI labels of one scan: (N,) uint16 semantic ids and (N,) uint16 instances."""

    frame: int
    semantic: np.ndarray
    instance: np.ndarray


@dataclass(frozen=True)
class ImuRecords:
    """IMU records (from OXTS) aligned with the scans of a sequence.

    times_s : (F,) seconds.
    accel_mps2 : (F, 3) specific force in the vehicle (OXTS x forward, y left, z up) frame.
    gyro_radps : (F, 3) angular rate in the same frame.
    frames : (F,) the odometry frame index of each record.
    source : "oxts" (KITTI raw) or "simulated".
    """

    times_s: np.ndarray
    accel_mps2: np.ndarray
    gyro_radps: np.ndarray
    frames: np.ndarray
    source: str


@runtime_checkable
class SequenceReader(Protocol):
    """What every stage reads a sequence through.

    ``frames`` lists the frames that have a pose; ``has_scan(f)`` says whether a scan file exists.
    ``scan`` raises MissingScanError for a frame without a scan and DataError for a corrupt one.
    """

    sequence: str
    root: Path
    calib: Calib

    @property
    def frames(self) -> Sequence[int]: ...

    @property
    def times_s(self) -> np.ndarray: ...

    @property
    def poses_world_velo(self) -> np.ndarray:
        """(F, 4, 4) T_world_velo of every frame that has a pose."""
        ...

    def has_scan(self, frame: int) -> bool: ...

    def scan(self, frame: int) -> Scan: ...

    def pose(self, frame: int) -> np.ndarray:
        """(4, 4) T_world_velo of one frame."""
        ...

    def labels(self, frame: int) -> Labels | None:
        """SemanticKITTI labels, or None when the sequence has none."""
        ...

    def imu(self) -> ImuRecords | None:
        """IMU records for the sequence, or None when none are available."""
        ...
