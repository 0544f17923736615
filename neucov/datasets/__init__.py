"""Sequence readers (KITTI odometry, SemanticKITTI labels, KITTI raw OXTS) and the KITTI writer."""

from neucov.datasets.kitti import KittiOdometryReader, read_calib, read_poses, read_times
from neucov.datasets.oxts import (
    ODOMETRY_TO_RAW,
    OXTS_FIELDS,
    OxtsRecords,
    RawDrive,
    raw_drive,
    raw_drive_folder,
    read_oxts,
    read_sequence_oxts,
)
from neucov.datasets.reader import Calib, ImuRecords, Labels, Scan, SequenceReader
from neucov.datasets.registry import available_readers, open_sequence, register_reader

__all__ = [
    "ODOMETRY_TO_RAW",
    "OXTS_FIELDS",
    "Calib",
    "ImuRecords",
    "KittiOdometryReader",
    "Labels",
    "OxtsRecords",
    "RawDrive",
    "Scan",
    "SequenceReader",
    "available_readers",
    "open_sequence",
    "raw_drive",
    "raw_drive_folder",
    "read_calib",
    "read_oxts",
    "read_poses",
    "read_sequence_oxts",
    "read_times",
    "register_reader",
]
