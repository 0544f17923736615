"""Write a simulated sequence in the KITTI odometry layout (the ``neucov simulate`` command).

Under ``root/``::

    sequences/XX/velodyne/NNNNNN.bin, labels/NNNNNN.label, calib.txt, times.txt
    sequences/XX/oxts/{data/NNNNNNNNNN.txt, timestamps.txt, dataformat.txt}   (KITTI raw layout)
    sequences/XX/calib_imu_to_velo.txt   identity (the IMU sits at the LiDAR origin)
    sequences/XX/sim_info.json           seed, parameters, route, segment of every frame
    poses/XX.txt                         T_world_cam0 = Tr @ T_world_velo @ Tr^-1 (KITTI's Tr)

Randomness: one numpy Generator per purpose, seeded from (seed, sequence, purpose[, frame]), so
the same seed and sequence give byte-identical files and a scan does not depend on the others.
"""

from __future__ import annotations

import json
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import neucov
from neucov.datasets.kitti_writer import (
    KITTI_TR_SEQ00,
    atomic_write,
    write_calib,
    write_labels,
    write_oxts,
    write_poses_velo,
    write_scan,
    write_times,
)
from neucov.errors import DataError
from neucov.sim.imu_simulator import draw_bias, oxts_records
from neucov.sim.lidar import Hdl64e, SimulatedScan, simulate_scan
from neucov.sim.sim_config import SimConfig
from neucov.sim.trajectory import plan_drive
from neucov.sim.world import build_world

_WORLD, _DRIVE, _SCAN, _IMU, _ROUTE = 1, 2, 3, 4, 5


@dataclass(frozen=True)
class SimulationResult:
    """What :func:`simulate_sequence` wrote.

    segments : segment name ("street", "tunnel", "turn", "field") -> frames in it, ascending.
    seconds : wall-clock time of the simulation.
    """

    root: Path
    sequence: str
    n_scans: int
    segments: dict[str, list[int]] = field(default_factory=dict)
    seconds: float = 0.0


def _rng(seed: int, sequence: str, *purpose: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(sequence.encode()), *purpose])


def imu_times(last_scan_s: float, rate_hz: float) -> np.ndarray:
    """Record times (s) at ``rate_hz`` from the first scan (t = 0) until one at or past the last
    scan, so every scan interval is covered; a record falls on a scan time whenever the rates
    allow (k / 100 and j / 10 are the same double when k = 10 j)."""
    n = int(np.ceil(last_scan_s * rate_hz - 1e-9)) + 1
    return np.arange(n) / rate_hz


def simulate_sequence(
    root: Path,
    sequence: str,
    settings: SimConfig,
    progress: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Simulate a drive through the procedural world and write it as KITTI sequence ``sequence``.

    Parameters
    ----------
    root : dataset root (the folder that holds ``sequences/`` and ``poses/``).
    sequence : sequence name, e.g. "00"; it enters the seed, so sequences differ.
    settings : the simulator's settings (:class:`SimConfig`; its ``sequences`` are not read).
    progress : called as progress(done, total) after every scan.

    Notes
    -----
    The degenerate stretches need distance, not scans: the sensor sees 120 m, so a tunnel or a
    field frame sees past the segment's ends unless the segment is long. Measured (seed 0, 10 Hz,
    8 m/s): smallest point-to-plane Hessian eigenvalue, street / tunnel and street / field, is
    3.6 / 1.0 for 100 scans (68 m), 18 / 5 for 300, 49 / 26 for 600 and 108 / 1216 for 1000
    scans (790 m). A lower ``scan_rate_hz`` covers the same distance with fewer scans.
    """
    started = time.perf_counter()
    root = Path(root)
    s = settings
    seed, n_scans = s.seed, s.n_scans
    route_rng = _rng(seed, sequence, _ROUTE) if s.varied_routes else None
    drive = plan_drive(
        n_scans, s.scan_rate_hz, s.speed_mps, _rng(seed, sequence, _DRIVE), route_rng
    )
    world = build_world(drive.route, _rng(seed, sequence, _WORLD))
    sensor = Hdl64e(
        n_beams=s.n_beams, n_azimuth=s.n_azimuth, range_noise_m=s.range_noise_m, dropout=s.dropout
    )
    n_points = []
    for frame in range(n_scans):
        scan = simulate_scan(
            world, drive.T_map_velo[frame], sensor, _rng(seed, sequence, _SCAN, frame)
        )
        write_scan(root, sequence, frame, scan.points_velo, scan.reflectance)
        write_labels(root, sequence, frame, scan.semantic, scan.instance)
        n_points.append(len(scan))
        if progress is not None:
            progress(frame + 1, n_scans)

    sequence_dir = root / "sequences" / sequence
    write_calib(root, sequence, KITTI_TR_SEQ00)
    write_times(root, sequence, drive.times_s)
    write_poses_velo(root, sequence, drive.T_world_velo, KITTI_TR_SEQ00)
    imu_rng = _rng(seed, sequence, _IMU)
    bias = draw_bias(s, imu_rng)
    imu_drive = drive.at(imu_times(drive.times_s[-1], s.imu_rate_hz))
    write_oxts(sequence_dir, imu_drive.times_s, oxts_records(imu_drive, s, bias, imu_rng))
    atomic_write(
        sequence_dir / "calib_imu_to_velo.txt",
        "R: 1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0\nT: 0.0 0.0 0.0\n",
    )
    segments: dict[str, list[int]] = {}
    for frame, name in enumerate(drive.segment):
        segments.setdefault(name, []).append(frame)
    speeds = drive.motion.speed(drive.times_s)
    info = {
        "generator": f"neucov.sim {neucov.__version__}",
        "seed": seed,
        "sequence": sequence,
        "parameters": s.parameters(),
        "sensor": {"mount_height_m": float(drive.T_map_velo[0, 2, 3]), **vars(sensor)},
        "imu_bias": {
            "accel_mps2": bias.accel_mps2.tolist(),
            "gyro_radps": bias.gyro_radps.tolist(),
        },
        "route": [vars(piece) for piece in drive.route.pieces],
        "drive_length_m": float(drive.station_m[-1] - drive.station_m[0]),
        "world_triangles": world.n_triangles,
        "T_map_world": drive.T_map_velo[0].tolist(),
        "frames": [
            {"frame": k, "segment": name, "station_m": float(s), "speed_mps": float(v), "points": n}
            for k, (name, s, v, n) in enumerate(
                zip(drive.segment, drive.station_m, speeds, n_points, strict=True)
            )
        ],
        "segments": segments,
    }
    atomic_write(sequence_dir / "sim_info.json", json.dumps(info, indent=1) + "\n")
    return SimulationResult(
        root=root,
        sequence=sequence,
        n_scans=n_scans,
        segments=segments,
        seconds=time.perf_counter() - started,
    )


class ScanRenderer:
    """Renders again the scans of a sequence that :func:`simulate_sequence` wrote, from its
    ``sim_info.json`` (settings and seed): the same drive and world, rebuilt once.

    ``render(frame)`` is the scan on disk (bit for bit once stored as float32);
    ``render(frame, draw)`` for draw >= 1 casts the same rays (the revolution's azimuth phase
    is the frame's) and draws the range noise, dropouts and reflectance noise again from a
    generator seeded by (seed, sequence, frame, draw): another realisation of the sensor's
    noise on the same scene.
    """

    def __init__(self, root: str | Path, sequence: str):
        info_path = Path(root) / "sequences" / sequence / "sim_info.json"
        try:
            info = json.loads(info_path.read_text())
        except (OSError, ValueError) as exc:
            raise DataError(f"not a simulated sequence: {exc}", info_path) from exc
        s = SimConfig(**info["parameters"])
        self.sequence, self.settings = sequence, s
        route_rng = _rng(s.seed, sequence, _ROUTE) if s.varied_routes else None
        self.drive = plan_drive(
            s.n_scans, s.scan_rate_hz, s.speed_mps, _rng(s.seed, sequence, _DRIVE), route_rng
        )
        self.world = build_world(self.drive.route, _rng(s.seed, sequence, _WORLD))
        self.sensor = Hdl64e(
            n_beams=s.n_beams, n_azimuth=s.n_azimuth, range_noise_m=s.range_noise_m,
            dropout=s.dropout,
        )  # fmt: skip

    def render(self, frame: int, draw: int = 0) -> SimulatedScan:
        """The scan of ``frame`` with noise realisation ``draw`` (0: the one on disk)."""
        s = self.settings
        if not 0 <= frame < s.n_scans:
            raise DataError(f"no simulated frame {frame} (0..{s.n_scans - 1})", frame=frame)
        rng = _rng(s.seed, self.sequence, _SCAN, frame)
        noise = _rng(s.seed, self.sequence, _SCAN, frame, draw) if draw else None
        return simulate_scan(self.world, self.drive.T_map_velo[frame], self.sensor, rng, noise)
