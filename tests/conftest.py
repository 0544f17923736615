"""Shared fixtures. The real KITTI sample lives outside the repository, in ../shared/kitti."""

from __future__ import annotations

from pathlib import Path

import pytest

KITTI_ROOT = Path(__file__).resolve().parents[2] / "shared" / "kitti"


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """Root of the real KITTI odometry sample (sequences/00 with 41 scans, poses 00-10)."""
    if not (KITTI_ROOT / "sequences" / "00" / "calib.txt").is_file():
        pytest.skip(f"real KITTI sample not found at {KITTI_ROOT}")
    return KITTI_ROOT
