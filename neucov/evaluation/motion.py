"""The motion model's input: IMU records of a frame range and where the IMU sits on the LiDAR.

Sources, in this order:

1. the reader's ``imu()`` (the simulator's OXTS records, or KITTI raw OXTS through the
   odometry -> raw table), at any rate, when its records cover the frames' time span;
2. otherwise records simulated from the ground truth (neucov.kalman.simulate_imu) with the
   given noise and bias, so a sequence without IMU still gets a motion model;
3. neither IMU nor ground truth: a DataError.

The filter's IMU model. Records simulated from ground truth carry a known error: the noise and
bias added to them (neucov.kalman.measured_noise measures it against the ground truth, into
``MotionInput.imu_noise``). :func:`matched_settings` gives the filter that noise as its IMU
model. On KITTI 00 (frames 0-40, ICP against a noisy prior map) a gyro model 15 times the
IMU's own noise makes the filter with the fixed covariance worse than ICP alone: it takes its
attitude from ICP, whose errors are correlated from scan to scan (lag-one correlation 0.9) and
with the translation errors, and gravity turns a 0.1 deg tilt into 1.7 cm/s^2 of acceleration
(docs/kitti.md has the measurements). A real IMU's noise is the settings' to state.

Extrinsic. ``calib_imu_to_velo.txt`` (KITTI raw's format: ``R: 9 floats``, ``T: 3 floats``)
gives T_velo_imu, p_velo = R p_imu + T. It is read from the sequence folder (the simulator writes
an identity there), else from the raw drive's date folder under ``oxts_root`` (where KITTI raw
keeps it), else the identity is assumed and the result says so. The OXTS frame is x forward,
y left, z up, like the Velodyne, so the identity is the right first guess.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neucov.datasets.reader import ImuRecords, SequenceReader
from neucov.errors import DataError, NeucovError
from neucov.kalman import measured_noise, simulate_imu
from neucov.kalman.imu import MeasuredImuNoise
from neucov.kalman.kalman_config import KalmanConfig
from neucov.lie import so3_exp

log = logging.getLogger(__name__)

EXTRINSIC_FILE = "calib_imu_to_velo.txt"
#: The factor beyond which the filter's IMU model and a simulated IMU's noise disagree (logged).
NOISE_MISMATCH_FACTOR = 2.0


@dataclass(frozen=True)
class MotionInput:
    """IMU records of the evaluated frames and the IMU's pose on the LiDAR.

    imu : IMU records (body = IMU frame) from the first evaluated frame's time to the last's, at
        the IMU's own rate, with a record at every frame's time (:func:`imu_timeline`); record i
        holds over [t_i, t_{i+1}).
    T_velo_imu : (4, 4) IMU pose in the LiDAR frame.
    imu_source : "reader oxts" (KITTI raw), "reader simulated" (the simulator's OXTS records) or
        "ground truth" (records simulated here from the ground-truth poses).
    extrinsic_source : the file T_velo_imu was read from, or "assumed identity".
    rows : (F,) the index in ``imu`` of each evaluated frame's record (0..F-1 when the IMU runs
        at the scan rate).
    T_level_world : (4, 4) rotation from the poses' world frame (the first scan's LiDAR frame,
        tilted by the vehicle's roll and pitch there) to a level frame whose z axis is up, where
        the filter's gravity is (0, 0, -g): from the OXTS roll and pitch of the sequence's first
        record (:func:`level_frame`); the identity for an IMU simulated from ground truth, which
        measures gravity along the world's z. A tilt of 0.5 deg left in would be a 0.09 m/s^2
        accelerometer error.
    level_source : where T_level_world came from.
    imu_noise : the records' per-record noise and bias against the ground truth when they were
        simulated from it (neucov.kalman.measured_noise), else None.
    """

    imu: ImuRecords
    T_velo_imu: np.ndarray
    imu_source: str
    extrinsic_source: str
    rows: np.ndarray
    T_level_world: np.ndarray = field(default_factory=lambda: np.eye(4))
    level_source: str = "world frame taken as level"
    imu_noise: MeasuredImuNoise | None = None

    @property
    def frame_times_s(self) -> np.ndarray:
        """(F,) the evaluated frames' times, seconds."""
        return np.asarray(self.imu.times_s, dtype=float)[self.rows]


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


#: Record and frame times closer than this are the same instant (text timestamps round).
_SAME_TIME_S = 1e-6


def imu_timeline(
    imu: ImuRecords, frames: Sequence[int], frame_times_s: np.ndarray
) -> tuple[ImuRecords, np.ndarray] | None:
    """The reader's records over the frames' time span, with a record at every frame's time.

    Records at any rate (one per scan, or the OXTS's 100 Hz) are kept from the first frame's
    time to the last's; a frame time that no record falls on gets a copy of the record before
    it (the zero-order hold the filter applies anyway: record i holds over [t_i, t_{i+1})).

    Returns the records (``frames``: the last evaluated frame at or before each record) and
    (F,) the index of each frame's record, or None when the records do not cover the span (no
    record at or before the first frame, none at or after the last).
    """
    t = np.asarray(imu.times_s, dtype=float)
    ft = np.asarray(frame_times_s, dtype=float)
    ok = np.isfinite(t)
    if not ok.any() or not np.isfinite(ft).all():
        return None
    if t[ok][0] > ft[0] + _SAME_TIME_S or t[ok][-1] < ft[-1] - _SAME_TIME_S:
        return None
    inside = np.flatnonzero(ok & (t >= ft[0] - _SAME_TIME_S) & (t <= ft[-1] + _SAME_TIME_S))
    held = np.searchsorted(t[ok], ft + _SAME_TIME_S, side="right") - 1  # record at each frame
    held = np.flatnonzero(ok)[held]
    on_record = np.abs(t[held] - ft) <= _SAME_TIME_S
    times = np.concatenate([t[inside], ft[~on_record]])
    source_rows = np.concatenate([inside, held[~on_record]])
    order = np.argsort(times, kind="stable")
    times, source_rows = times[order], source_rows[order]
    frame_times = np.where(on_record, t[held], ft)
    rows = np.searchsorted(times, frame_times - _SAME_TIME_S / 2)
    frames = np.asarray([int(f) for f in frames])
    owner = np.searchsorted(frame_times, times + _SAME_TIME_S / 2, side="right") - 1
    timeline = ImuRecords(
        times_s=times,
        accel_mps2=np.asarray(imu.accel_mps2, dtype=float)[source_rows],
        gyro_radps=np.asarray(imu.gyro_radps, dtype=float)[source_rows],
        frames=frames[np.clip(owner, 0, None)],
        source=imu.source,
    )
    return timeline, rows


def level_frame(reader: SequenceReader, T_velo_imu: np.ndarray) -> tuple[np.ndarray, str]:
    """T_level_world from the OXTS attitude of the sequence's first record (frame 0, the world).

    R_level_imu = Ry(pitch) Rx(roll) (OXTS: R_map_imu = Rz(yaw) Ry(pitch) Rx(roll)), and the
    world is the LiDAR frame of frame 0, so R_level_world = R_level_imu @ R_velo_imu^T. The
    identity, said so, when the reader has no OXTS attitude at frame 0.
    """
    oxts = getattr(reader, "oxts", lambda: None)()
    times = np.asarray(reader.times_s, dtype=float)
    if oxts is None or len(oxts) == 0 or not np.isfinite(times[0]):
        return np.eye(4), "no OXTS attitude: world frame taken as level"
    roll, pitch = float(oxts.roll[0]), float(oxts.pitch[0])
    if not (np.isfinite(roll) and np.isfinite(pitch)):
        raise DataError(f"OXTS roll {roll} / pitch {pitch} of the first record", oxts.path, 0)
    T = np.eye(4)
    R_level_imu = so3_exp(np.array([0.0, pitch, 0.0])) @ so3_exp(np.array([roll, 0.0, 0.0]))
    T[:3, :3] = R_level_imu @ np.asarray(T_velo_imu)[:3, :3].T
    return T, f"OXTS roll {np.rad2deg(roll):.3f} deg, pitch {np.rad2deg(pitch):.3f} deg at frame 0"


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
    frame_times = np.asarray(reader.times_s, dtype=float)[frames]
    timeline = None if records is None else imu_timeline(records, frames, frame_times)
    if timeline is not None:
        imu, rows = timeline
        T_level_world, level_source = level_frame(reader, T_velo_imu)
        return MotionInput(
            imu, T_velo_imu, f"reader {imu.source}", extrinsic_source, rows, T_level_world,
            level_source,
        )  # fmt: skip
    try:
        T_world_velo = np.stack([reader.pose(f) for f in frames])
    except (NeucovError, IndexError, KeyError) as exc:
        raise DataError(
            f"sequence {reader.sequence} has no IMU records for frames {frames[0]}..{frames[-1]} "
            f"and no ground truth to simulate them from ({exc})",
            reader.root,
        ) from exc
    times = frame_times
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
    noise = measured_noise(T_world_velo @ T_velo_imu, times, imu, settings.gravity_mps2)
    _log_mismatch(reader.sequence, settings, noise)
    return MotionInput(
        imu, T_velo_imu, "ground truth", extrinsic_source, np.arange(len(frames)),
        imu_noise=noise,
    )  # fmt: skip


def _log_mismatch(sequence: str, settings: KalmanConfig, noise: MeasuredImuNoise) -> None:
    pairs = (
        ("gyro", settings.gyro_noise_radps, noise.gyro_noise_radps, "rad/s"),
        ("accel", settings.accel_noise_mps2, noise.accel_noise_mps2, "m/s^2"),
    )
    for name, assumed, actual, unit in pairs:
        lo, hi = sorted((assumed, actual))
        if hi > NOISE_MISMATCH_FACTOR * lo:
            log.warning(
                "sequence %s: the filter assumes %s noise %.3g %s, the IMU simulated from ground "
                "truth has %.3g (neucov.evaluation.motion.matched_settings gives it that)",
                sequence, name, assumed, unit, actual,
            )  # fmt: skip


def matched_settings(settings: KalmanConfig, motion: MotionInput) -> KalmanConfig:
    """The kalman section with the filter's IMU model (gyro_noise_radps, accel_noise_mps2) set to
    the noise the records carry when they were simulated from ground truth (motion.imu_noise);
    the settings unchanged for a reader's IMU, whose noise only the settings can state."""
    if motion.imu_noise is None:
        return settings
    return settings.model_copy(
        update={
            "gyro_noise_radps": motion.imu_noise.gyro_noise_radps,
            "accel_noise_mps2": motion.imu_noise.accel_noise_mps2,
        }
    )
