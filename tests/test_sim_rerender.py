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


def test_rerender_noise_gives_draws_past_zero_their_own_scan_noise(sim_root: Path):
    # Draw 0 registers the scan on disk, reduced; draw d >= 1 the scan rendered again with noise
    # realisation d, reduced the same way; the maps are the map draws' either way. Off, every
    # draw registers the scan on disk, and the config hash is the one without the field.
    from neucov.config import build_config
    from neucov.generation import ProblemBuilder
    from neucov.generation.localmap import LocalMapConfig, voxel_down_sample
    from neucov.sim import ScanRenderer

    base = dict(
        n_prev=3, n_next=2, scan_voxel_m=0.5, edge_policy="partial", pose_noise_m=0.01,
        map_draws=3,
    )  # fmt: skip
    reader = KittiOdometryReader(sim_root, "00")
    on = ProblemBuilder(reader, LocalMapConfig(**base, rerender_noise=True), seed=0)
    off = ProblemBuilder(reader, LocalMapConfig(**base), seed=0)
    renderer = ScanRenderer(sim_root, "00")
    frame = 8
    for draw in range(3):
        p_on, p_off = on.build(frame, draw).problem, off.build(frame, draw).problem
        np.testing.assert_array_equal(p_on.map_points, p_off.map_points)
        if draw == 0:
            np.testing.assert_array_equal(p_on.scan_points, p_off.scan_points)
        else:
            scan = renderer.render(frame, draw).points_velo.astype(np.float32)
            expected = voxel_down_sample(scan.astype(np.float64), 0.5)
            np.testing.assert_array_equal(p_on.scan_points, expected)
            assert not np.array_equal(p_on.scan_points, p_off.scan_points)
    assert (
        build_config({"local_map": base}).result_hash()
        != build_config({"local_map": {**base, "rerender_noise": True}}).result_hash()
    )
    with pytest.raises(ValueError, match="needs map_draws > 1"):
        LocalMapConfig(rerender_noise=True)


def test_a_config_stored_without_rerender_noise_keeps_its_hash():
    # A stored config whose local map has no rerender_noise rebuilds (the field at its default,
    # which the hash leaves out) to the hash its rows carry.
    import json

    from neucov.config import build_config

    stored = json.loads(
        (
            Path(__file__).resolve().parents[1] / "docs/results/map_draws_noise_2026-12-24.json"
        ).read_text()
    )
    legacy = json.loads(json.dumps(stored["config"]))
    legacy["local_map"].pop("rerender_noise", None)  # as stored before the field existed
    assert build_config(legacy).result_hash() == stored["config_hash"]
    assert build_config(stored["config"]).result_hash() == stored["config_hash"]
