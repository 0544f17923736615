"""Scans rendered again from a simulated sequence's sim_info.json: the stored scan, and other
realisations of the sensor's noise on the same rays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from neucov.datasets import KittiOdometryReader
from neucov.errors import DataError


def test_draw_zero_is_the_stored_scan_and_other_draws_redraw_only_the_noise(sim_root: Path):
    from neucov.sim import ScanRenderer

    renderer = ScanRenderer(sim_root, "00")
    stored = KittiOdometryReader(sim_root, "00").scan(7).points_velo
    again = renderer.render(7)
    # KITTI .bin files hold float32: the render, so rounded, is the file.
    np.testing.assert_array_equal(again.points_velo.astype(np.float32), stored)

    other = renderer.render(7, draw=1)
    assert not np.array_equal(other.points_velo, again.points_velo)
    # The same rays: a direction of draw 1 is a direction of draw 0 (to the float32 rounding of
    # unit vectors), and the ranges along shared rays differ by two independent noise draws.
    d0 = again.points_velo / np.linalg.norm(again.points_velo, axis=1, keepdims=True)
    d1 = other.points_velo / np.linalg.norm(other.points_velo, axis=1, keepdims=True)
    dist, idx = cKDTree(d0).query(d1)
    shared = dist < 1e-9
    dr = np.linalg.norm(other.points_velo[shared], axis=1) - np.linalg.norm(
        again.points_velo[idx[shared]], axis=1
    )
    sigma = renderer.settings.range_noise_m
    assert abs(np.mean(dr)) < 0.1 * sigma
    assert np.std(dr) == pytest.approx(np.sqrt(2) * sigma, rel=0.05)
    # Dropout drawn again: rays kept in draw 1 that draw 0 dropped, about 5% of them.
    assert 0.02 < 1 - shared.mean() < 0.08
    assert abs(len(other) - len(again)) < 0.02 * len(again)
    # Draws are reproducible and distinct from each other.
    np.testing.assert_array_equal(renderer.render(7, draw=1).points_velo, other.points_velo)
    assert not np.array_equal(renderer.render(7, draw=2).points_velo, other.points_velo)
    with pytest.raises(DataError, match="frame 30"):
        renderer.render(30)


def test_a_sequence_without_sim_info_is_refused(tmp_path: Path):
    from neucov.sim import ScanRenderer

    with pytest.raises(DataError, match="not a simulated sequence"):
        ScanRenderer(tmp_path, "00")
