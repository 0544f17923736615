"""OXTS (GPS/IMU) records in the KITTI raw layout, and where each odometry sequence's records are.

A raw drive folder holds ``oxts/data/NNNNNNNNNN.txt`` (30 space-separated fields per record),
``oxts/timestamps.txt`` (one calendar time per record) and ``oxts/dataformat.txt``. Accelerations
(ax, ay, az) and angular rates (wx, wy, wz) are in the OXTS vehicle frame: x forward, y left,
z up.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from neucov.datasets.files import read_text
from neucov.errors import DataError, NeucovError

OXTS_DESCRIPTIONS: dict[str, str] = {
    "lat": "latitude of the oxts-unit (deg)",
    "lon": "longitude of the oxts-unit (deg)",
    "alt": "altitude of the oxts-unit (m)",
    "roll": "roll angle (rad), 0 = level, positive = left side up (-pi..pi)",
    "pitch": "pitch angle (rad), 0 = level, positive = front down (-pi/2..pi/2)",
    "yaw": "heading (rad), 0 = east, positive = counter clockwise (-pi..pi)",
    "vn": "velocity towards north (m/s)",
    "ve": "velocity towards east (m/s)",
    "vf": "forward velocity, i.e. parallel to earth-surface (m/s)",
    "vl": "leftward velocity, i.e. parallel to earth-surface (m/s)",
    "vu": "upward velocity, i.e. perpendicular to earth-surface (m/s)",
    "ax": "acceleration in x, i.e. in direction of vehicle front (m/s^2)",
    "ay": "acceleration in y, i.e. in direction of vehicle left (m/s^2)",
    "az": "acceleration in z, i.e. in direction of vehicle top (m/s^2)",
    "af": "forward acceleration (m/s^2)",
    "al": "leftward acceleration (m/s^2)",
    "au": "upward acceleration (m/s^2)",
    "wx": "angular rate around x (rad/s)",
    "wy": "angular rate around y (rad/s)",
    "wz": "angular rate around z (rad/s)",
    "wf": "angular rate around forward axis (rad/s)",
    "wl": "angular rate around leftward axis (rad/s)",
    "wu": "angular rate around upward axis (rad/s)",
    "pos_accuracy": "position accuracy (north/east in m)",
    "vel_accuracy": "velocity accuracy (north/east in m/s)",
    "navstat": "navigation status",
    "numsats": "number of satellites tracked by primary GPS receiver",
    "posmode": "position mode of primary GPS receiver",
    "velmode": "velocity mode of primary GPS receiver",
    "orimode": "orientation mode of primary GPS receiver",
}
OXTS_FIELDS: tuple[str, ...] = tuple(OXTS_DESCRIPTIONS)
"""The 30 OXTS field names in file order (ax, ay, az are 11-13; wx, wy, wz are 17-19)."""
_INDEX = {name: i for i, name in enumerate(OXTS_FIELDS)}


@dataclass(frozen=True)
class RawDrive:
    """Where an odometry sequence lies in KITTI raw: drive ``<date>_drive_<drive>``, frames
    ``first..last`` inclusive (odometry frame 0 is raw frame ``first``)."""

    date: str
    drive: str
    first: int
    last: int
    public: bool = True


# From the KITTI odometry devkit readme (odometry sequence -> raw drive, frame range).
ODOMETRY_TO_RAW: dict[str, RawDrive] = {
    "00": RawDrive("2011_10_03", "0027", 0, 4540),
    "01": RawDrive("2011_10_03", "0042", 0, 1100),
    "02": RawDrive("2011_10_03", "0034", 0, 4660),
    "03": RawDrive("2011_09_26", "0067", 0, 800, public=False),
    "04": RawDrive("2011_09_30", "0016", 0, 270),
    "05": RawDrive("2011_09_30", "0018", 0, 2760),
    "06": RawDrive("2011_09_30", "0020", 0, 1100),
    "07": RawDrive("2011_09_30", "0027", 0, 1100),
    "08": RawDrive("2011_09_30", "0028", 1100, 5170),
    "09": RawDrive("2011_09_30", "0033", 0, 1590),
    "10": RawDrive("2011_09_30", "0034", 0, 1200),
}


@dataclass(frozen=True)
class OxtsRecords:
    """OXTS records of one drive.

    times_s : (F,) seconds since the first record (from timestamps.txt).
    fields : (F, 30) in the order of :data:`OXTS_FIELDS`.
    path : the ``oxts`` folder they were read from.
    """

    times_s: np.ndarray
    fields: np.ndarray
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.times_s)

    def field(self, name: str) -> np.ndarray:
        """(F,) one named field, e.g. ``"vf"``."""
        return self.fields[:, _INDEX[name]]

    def slice(self, first: int, stop: int) -> OxtsRecords:
        """Records ``first..stop-1``, times kept relative to the first record of the drive."""
        return OxtsRecords(self.times_s[first:stop], self.fields[first:stop], self.path)

    lat = property(lambda self: self.field("lat"), doc="(F,) latitude, degrees")
    lon = property(lambda self: self.field("lon"), doc="(F,) longitude, degrees")
    alt = property(lambda self: self.field("alt"), doc="(F,) altitude, metres")
    roll = property(lambda self: self.field("roll"), doc="(F,) roll, radians")
    pitch = property(lambda self: self.field("pitch"), doc="(F,) pitch, radians")
    yaw = property(lambda self: self.field("yaw"), doc="(F,) heading, radians, 0 = east")
    vf = property(lambda self: self.field("vf"), doc="(F,) forward velocity, m/s")
    vl = property(lambda self: self.field("vl"), doc="(F,) leftward velocity, m/s")
    vu = property(lambda self: self.field("vu"), doc="(F,) upward velocity, m/s")
    ax = property(lambda self: self.field("ax"), doc="(F,) acceleration along vehicle x, m/s^2")
    ay = property(lambda self: self.field("ay"), doc="(F,) acceleration along vehicle y, m/s^2")
    az = property(lambda self: self.field("az"), doc="(F,) acceleration along vehicle z, m/s^2")
    wx = property(lambda self: self.field("wx"), doc="(F,) angular rate about vehicle x, rad/s")
    wy = property(lambda self: self.field("wy"), doc="(F,) angular rate about vehicle y, rad/s")
    wz = property(lambda self: self.field("wz"), doc="(F,) angular rate about vehicle z, rad/s")

    @property
    def accel_mps2(self) -> np.ndarray:
        """(F, 3) ax, ay, az in the vehicle frame, m/s^2."""
        return self.fields[:, _INDEX["ax"] : _INDEX["az"] + 1]

    @property
    def gyro_radps(self) -> np.ndarray:
        """(F, 3) wx, wy, wz in the vehicle frame, rad/s."""
        return self.fields[:, _INDEX["wx"] : _INDEX["wz"] + 1]


def _parse_timestamp(text: str, path: Path, line_no: int) -> tuple[datetime, float]:
    """'2011-10-03 12:55:34.670698061' -> (whole seconds, fraction); datetime keeps only µs."""
    whole, _, fraction = text.strip().partition(".")
    try:
        moment = datetime.strptime(whole, "%Y-%m-%d %H:%M:%S")
        return moment, float(f"0.{fraction}") if fraction else 0.0
    except ValueError as exc:
        raise DataError(f"line {line_no}: bad timestamp {text.strip()!r}", path) from exc


def read_timestamps(path: str | Path) -> np.ndarray:
    """Read a KITTI raw ``timestamps.txt`` as (F,) seconds since its first line."""
    path = Path(path)
    lines = [
        (i, s)
        for i, s in enumerate(read_text(path, "timestamps file").splitlines(), 1)
        if s.strip()
    ]
    parsed = [_parse_timestamp(s, path, i) for i, s in lines]
    if not parsed:
        return np.zeros(0)
    t0, f0 = parsed[0]
    return np.array([(t - t0).total_seconds() + (f - f0) for t, f in parsed])


def _check_dataformat(path: Path) -> None:
    if not path.is_file():
        return  # optional in practice; the field order is fixed by the devkit
    names = [line.split(":", 1)[0].strip() for line in read_text(path).splitlines() if line.strip()]
    if tuple(names) != OXTS_FIELDS:
        raise DataError(f"expected the 30 OXTS fields {OXTS_FIELDS}, found {names}", path)


def read_oxts(folder: str | Path) -> OxtsRecords:
    """Read ``folder/oxts`` (KITTI raw layout).

    Parameters
    ----------
    folder : a raw drive folder (``.../2011_10_03_drive_0027_sync``) or a sequence folder.

    Raises
    ------
    DataError : missing folder, a record without 30 fields, a gap in the record numbering, or a
        timestamp count that differs from the record count.
    """
    oxts = Path(folder) / "oxts"
    data = oxts / "data"
    if not data.is_dir():
        raise DataError("no OXTS data folder", data)
    _check_dataformat(oxts / "dataformat.txt")
    files = sorted(data.glob("*.txt"))
    rows = []
    for expected, file in enumerate(files):
        if not file.stem.isdigit() or int(file.stem) != expected:
            raise DataError(f"expected record {expected:010d}.txt next, found {file.name}", data)
        values = read_text(file, "an OXTS record", expected).split()
        if len(values) != len(OXTS_FIELDS):
            raise DataError(f"expected {len(OXTS_FIELDS)} fields, found {len(values)}", file)
        try:
            rows.append([float(v) for v in values])
        except ValueError as exc:
            raise DataError(f"non-numeric field: {exc}", file, expected) from exc
    times_s = read_timestamps(oxts / "timestamps.txt")
    if len(times_s) != len(rows):
        raise DataError(
            f"{len(times_s)} timestamps but {len(rows)} records in {data}", oxts / "timestamps.txt"
        )
    fields = np.array(rows, dtype=np.float64).reshape(len(rows), len(OXTS_FIELDS))
    return OxtsRecords(times_s=times_s, fields=fields, path=oxts)


def raw_drive(sequence: str) -> RawDrive:
    """The raw drive and frame range of odometry sequence ``sequence`` ("00".."10").

    Raises
    ------
    NeucovError : the sequence is not in the devkit's table, or its raw drive is not public (03).
    """
    drive = ODOMETRY_TO_RAW.get(sequence)
    if drive is None:
        raise NeucovError(
            f"no KITTI raw drive is known for odometry sequence {sequence!r}; "
            f"known: {', '.join(ODOMETRY_TO_RAW)}"
        )
    if not drive.public:
        raise NeucovError(
            f"odometry sequence {sequence}'s raw drive {drive.date}_drive_{drive.drive} is not "
            "publicly available from KITTI, so it has no OXTS records"
        )
    return drive


def raw_drive_folder(oxts_root: str | Path, sequence: str) -> Path:
    """``oxts_root/<date>/<date>_drive_<nnnn>_sync`` for odometry sequence ``sequence``.

    Raises
    ------
    NeucovError : see :func:`raw_drive`.
    DataError : the folder does not exist.
    """
    drive = raw_drive(sequence)
    folder = Path(oxts_root) / drive.date / f"{drive.date}_drive_{drive.drive}_sync"
    if not folder.is_dir():
        raise DataError(f"raw drive folder for odometry sequence {sequence} is missing", folder)
    return folder


def read_sequence_oxts(oxts_root: str | Path, sequence: str) -> OxtsRecords:
    """The OXTS records of odometry sequence ``sequence``: record i belongs to odometry frame i.

    Raises
    ------
    DataError : the raw drive has fewer records than the sequence's frame range needs.
    """
    drive = raw_drive(sequence)
    records = read_oxts(raw_drive_folder(oxts_root, sequence))
    if len(records) <= drive.last:
        raise DataError(
            f"sequence {sequence} needs raw records {drive.first}..{drive.last}, "
            f"the drive has {len(records)}",
            records.path,
        )
    return records.slice(drive.first, drive.last + 1)
