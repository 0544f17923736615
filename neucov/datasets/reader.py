"""The one protocol every sequence reader implements, so simulated and real data read the same way.

Frames: points of a scan are in the LiDAR frame ("velo"); poses are T_world_velo, the LiDAR pose
relative to the first LiDAR frame of the sequence (KITTI convention after converting from cam0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np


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
    """

    frame: int
    points_velo: np.ndarray
    reflectance: np.ndarray
    n_dropped_nonfinite: int = 0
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
