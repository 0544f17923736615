"""The motion model's input: IMU records of a frame range and where the IMU sits on the LiDAR.

Sources, in this order:

1. the reader's ``imu()`` (the simulator's OXTS records, or KITTI raw OXTS through the
   odometry -> raw table), when it has one record for every frame of the range;
2. otherwise records simulated from the ground truth (neucov.kalman.simulate_imu) with the
   given noise and bias, so a sequence without IMU still gets a motion model;
3. neither IMU nor ground truth: a DataError.

Extrinsic. ``calib_imu_to_velo.txt`` (KITTI raw's format: ``R: 9 floats``, ``T: 3 floats``)
gives T_velo_imu, p_velo = R p_imu + T. It is read from the sequence folder (the simulator writes
an identity there), else from the raw drive's date folder under ``oxts_root`` (where KITTI raw
keeps it), else the identity is assumed and the result says so. The OXTS frame is x forward,
y left, z up, like the Velodyne, so the identity is the right first guess.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neucov.datasets.reader import ImuRecords, SequenceReader
from neucov.errors import DataError, NeucovError
from neucov.kalman import simulate_imu
from neucov.kalman.kalman_config import KalmanConfig

EXTRINSIC_FILE = "calib_imu_to_velo.txt"


@dataclass(frozen=True)
class MotionInput:
    """IMU records of the evaluated frames and the IMU's pose on the LiDAR.

    imu : F records, one per frame, record k at the time of frame k (body = IMU frame).
    T_velo_imu : (4, 4) IMU pose in the LiDAR frame.
    imu_source : "reader oxts" (KITTI raw), "reader simulated" (the simulator's OXTS records) or
        "ground truth" (records simulated here from the ground-truth poses).
    extrinsic_source : the file T_velo_imu was read from, or "assumed identity".
    """

    imu: ImuRecords
    T_velo_imu: np.ndarray
    imu_source: str
    extrinsic_source: str


def read_imu_to_velo(path: str | Path) -> np.ndarray:
    """(4, 4) T_velo_imu from a KITTI raw ``calib_imu_to_velo.txt`` (``R:`` 9 and ``T:`` 3 floats).

    Raises
    ------
    DataError : missing R or T, a wrong count of values, or an R that is not a rotation.
    """
    path = Path(path)
    values: dict[str, list[float]] = {}
    for line in path.read_text().splitlines():
        key, sep, rest = line.partition(":")
        if sep and key.strip() in ("R", "T"):
            try:
                values[key.strip()] = [float(v) for v in rest.split()]
            except ValueError as exc:
                raise DataError(f"non-numeric {key.strip()}: {exc}", path) from exc
    if len(values.get("R", [])) != 9 or len(values.get("T", [])) != 3:
        raise DataError(f"expected R (9 values) and T (3 values), got {values}", path)
    T = np.eye(4)
    T[:3, :3] = np.reshape(values["R"], (3, 3))
    T[:3, 3] = values["T"]
    R = T[:3, :3]
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0):
        raise DataError(f"R is not a rotation: {R.tolist()}", path)
    return T


def imu_extrinsic(
    reader: SequenceReader, oxts_root: str | Path | None = None
) -> tuple[np.ndarray, str]:
    """T_velo_imu of a sequence and where it came from (see the module docstring)."""
    candidates = [reader.root / "sequences" / reader.sequence / EXTRINSIC_FILE]
    if oxts_root is not None:
        from neucov.datasets.oxts import ODOMETRY_TO_RAW

        drive = ODOMETRY_TO_RAW.get(reader.sequence)
        if drive is not None:
            date = Path(oxts_root) / drive.date
            candidates += [
                date / EXTRINSIC_FILE,
                date / f"{drive.date}_drive_{drive.drive}_sync" / EXTRINSIC_FILE,
            ]
    for path in candidates:
        if path.is_file():
            return read_imu_to_velo(path), str(path)
    return np.eye(4), "assumed identity"


def _imu_of_frames(imu: ImuRecords, frames: Sequence[int]) -> ImuRecords | None:
    """The reader's records of exactly these frames, one each; None when some frame has none."""
    rec_frames = np.asarray(imu.frames)
    index = []
    for f in frames:
        hits = np.flatnonzero(rec_frames == f)
        if len(hits) != 1:
            return None
        index.append(int(hits[0]))
    idx = np.asarray(index)
    return ImuRecords(
        times_s=np.asarray(imu.times_s, dtype=float)[idx],
        accel_mps2=np.asarray(imu.accel_mps2, dtype=float)[idx],
        gyro_radps=np.asarray(imu.gyro_radps, dtype=float)[idx],
        frames=np.asarray(frames),
        source=imu.source,
    )


def motion_input(
    reader: SequenceReader,
    frames: Sequence[int],
    settings: KalmanConfig,
    *,
    oxts_root: str | Path | None = None,
    seed: int = 0,
) -> MotionInput:
    """IMU records for ``frames`` (ascending, consecutive scans) from the best available source.

    Parameters
    ----------
    reader : the sequence.
    frames : the evaluated frames, ascending.
    settings : the kalman section: use_reader_imu (False forces the simulated IMU even when the
        reader has records), sim_imu_* (white noise per record and constant biases of the
        simulated IMU, body frame) and gravity_mps2 (the gravity it measures).
    oxts_root : KITTI raw root, only to find the raw drive's extrinsic file.
    seed : seed of the simulated IMU's noise.

    Raises
    ------
    DataError : no usable IMU and no ground-truth pose for some frame.
    """
    frames = [int(f) for f in frames]
    T_velo_imu, extrinsic_source = imu_extrinsic(reader, oxts_root)
    records = reader.imu() if settings.use_reader_imu else None
    imu = None if records is None else _imu_of_frames(records, frames)
    if imu is not None:
        return MotionInput(imu, T_velo_imu, f"reader {imu.source}", extrinsic_source)
    try:
        T_world_velo = np.stack([reader.pose(f) for f in frames])
    except (NeucovError, IndexError, KeyError) as exc:
        raise DataError(
            f"sequence {reader.sequence} has no IMU records for frames {frames[0]}..{frames[-1]} "
            f"and no ground truth to simulate them from ({exc})",
            reader.root,
        ) from exc
    times = np.asarray(reader.times_s, dtype=float)[frames]
    if not np.isfinite(T_world_velo).all() or not np.isfinite(times).all():
        raise DataError(
            f"sequence {reader.sequence} has no IMU records and its ground truth or times for "
            f"frames {frames[0]}..{frames[-1]} are not finite",
            reader.root,
        )
    imu = simulate_imu(
        T_world_velo @ T_velo_imu,
        times,
        accel_noise=settings.sim_imu_accel_noise_mps2,
        gyro_noise=settings.sim_imu_gyro_noise_radps,
        accel_bias=np.asarray(settings.sim_imu_accel_bias_mps2, dtype=float),
        gyro_bias=np.asarray(settings.sim_imu_gyro_bias_radps, dtype=float),
        seed=seed,
        gravity=settings.gravity_mps2,
        frames=np.asarray(frames),
    )
    return MotionInput(imu, T_velo_imu, "ground truth", extrinsic_source)
