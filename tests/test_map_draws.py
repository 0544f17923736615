"""Trials spread over several realisations of the prior map (`local_map.map_draws`)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
from test_open3d_engine import room_problem

from neucov.config import NeucovConfig, build_config
from neucov.errors import ConfigError
from neucov.generation.localmap import ProblemBuilder, mapping_pose
from neucov.generation.montecarlo import run_trials
from neucov.icp.engine import IcpBatchResult, IcpConfig, IcpProblem
from neucov.icp.open3d_engine import Open3dEngine
from neucov.lie import se3_exp, se3_inv, se3_log


class _PerProblem:
    """An engine whose result names the problem and the start it was given: problem d returns
    the start moved by exp([d, 0, 0, 0, 0, 0])."""

    name = "per-problem"

    def __init__(self, problems):
        self.index = {id(p): d for d, p in enumerate(problems)}

    def register(self, problem: IcpProblem, T_init: np.ndarray) -> IcpBatchResult:
        d = self.index[id(problem)]
        n = len(T_init)
        T = T_init @ se3_exp(np.array([float(d), 0, 0, 0, 0, 0]))
        return IcpBatchResult(T, np.full(n, 1.0 - 0.1 * d), np.full(n, 0.01 * d), np.full(n, d))


def test_trial_i_registers_against_draw_i_mod_k_and_returns_in_trial_order():
    problems = [room_problem(np.eye(4), seed=s) for s in range(3)]
    xi_init = np.random.default_rng(0).normal(0.0, 0.01, size=(7, 6))
    mc = run_trials(problems, _PerProblem(problems), xi_init)
    draw = np.arange(7) % 3
    np.testing.assert_array_equal(mc.iterations, draw)
    np.testing.assert_allclose(mc.fitness, 1.0 - 0.1 * draw)
    # Each trial's error is its own start followed by its draw's shift.
    for i in range(7):
        expected = se3_log(se3_exp(xi_init[i]) @ se3_exp(np.array([draw[i], 0, 0, 0, 0, 0.0])))
        np.testing.assert_allclose(mc.xi_err[i], expected, atol=1e-12)
    with pytest.raises(ValueError, match="at least one trial"):
        run_trials(problems, _PerProblem(problems), xi_init[:2])


def test_two_maps_give_each_trial_what_its_map_alone_gives_with_open3d():
    """The reference: Open3D on each map alone, from the same starts."""
    maps = [room_problem(np.eye(4)), room_problem(se3_exp(np.array([0.02, 0, 0, 0, 0, 0.004])))]
    engine = Open3dEngine(IcpConfig(max_correspondence_m=2.0, max_iterations=50))
    xi_init = np.random.default_rng(1).normal(0.0, [0.05] * 3 + [0.01] * 3, size=(6, 6))
    both = run_trials(maps, engine, xi_init)
    for d, p in enumerate(maps):
        alone = run_trials(p, engine, xi_init[d::2])
        np.testing.assert_allclose(both.xi_err[d::2], alone.xi_err, atol=1e-12)
    # The second map is the scan moved by 2 cm: its trials converge there, the first's at zero.
    assert np.abs(both.xi_err[0::2, 0]).max() < 1e-3
    assert np.abs(both.xi_err[1::2, 0] - 0.02).max() < 2e-3


def test_draw_zero_is_the_filters_map_and_other_draws_are_independent_realisations():
    T = se3_exp(np.array([3.0, -1.0, 0.5, 0.0, 0.0, 0.4]))
    sigma_m, sigma_rad = 0.01, np.deg2rad(0.05)
    # Draw 0 is keyed as the prior map always was, so the filter's map does not move.
    rng = np.random.default_rng([7, zlib.crc32(b"03"), 12, 0x6D6170])
    legacy = T @ se3_exp(rng.standard_normal(6) * np.array([sigma_m] * 3 + [sigma_rad] * 3))
    np.testing.assert_array_equal(mapping_pose(T, 7, "03", 12, sigma_m, sigma_rad), legacy)
    np.testing.assert_array_equal(mapping_pose(T, 7, "03", 12, sigma_m, sigma_rad, 0), legacy)
    noise = np.array(
        [
            se3_log(se3_inv(T) @ mapping_pose(T, 7, "03", 12, sigma_m, sigma_rad, d))
            for d in range(1, 2001)
        ]
    )
    # N(0, diag(sigma^2)) per draw: standard deviations within 5% (2000 draws), no correlation.
    np.testing.assert_allclose(noise.std(axis=0), [sigma_m] * 3 + [sigma_rad] * 3, rtol=0.05)
    corr = np.corrcoef(noise[:-1, 0], noise[1:, 0])[0, 1]
    assert abs(corr) < 0.1


def test_one_draw_keeps_the_hash_more_draws_change_it_and_bad_settings_are_refused():
    base = {"local_map": {"pose_noise_m": 0.01}}
    one = build_config({"local_map": {"pose_noise_m": 0.01, "map_draws": 1}})
    assert one.result_hash() == build_config(base).result_hash()
    # The hash every table written before the field existed carries (NeucovConfig() then).
    assert NeucovConfig().result_hash() == "b6c72dd53b570916"
    three = build_config({"local_map": {"pose_noise_m": 0.01, "map_draws": 3}})
    assert three.result_hash() != one.result_hash()
    with pytest.raises(ConfigError, match="pose_noise"):
        build_config({"local_map": {"map_draws": 3}})
    with pytest.raises(ConfigError, match="at least one trial"):
        build_config(
            {"local_map": {"pose_noise_m": 0.01, "map_draws": 9}, "perturbation": {"n_trials": 8}}
        )


def test_generation_over_map_draws_keeps_the_filters_map_and_widens_y(sim_root):
    """On the simulator: draw 0 (closed forms, map, trial 0) is the single-draw run's; the other
    draws' errors differ, so Y's spread about its mean grows with the map's error."""
    from neucov.datasets import KittiOdometryReader
    from neucov.generation import job
    from neucov.icp.factory import make_engine

    def frame_row(draws: int) -> dict:
        cfg = build_config({
            "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial",
                          "pose_noise_m": 0.01, "pose_noise_deg": 0.05, "map_draws": draws},
            "perturbation": {"regime": "deployment", "n_trials": 12,
                             "sigma_m": [0.02, 0.01, 0.01], "sigma_deg": [0.03, 0.03, 0.03]},
            "icp": {"engine": "fast", "max_iterations": 30},
            "generation": {"icp_threads": 1},
        })  # fmt: skip
        reader = KittiOdometryReader(sim_root, "00")
        builder = ProblemBuilder(reader, cfg.local_map, cfg.seed)
        engine = make_engine(cfg.icp, cfg.generation.icp_threads)
        row, trials = job.process_frame(10, builder, cfg, engine)
        return {**row, "xi_err": np.array([t["xi_err"] for t in trials])}

    one, four = frame_row(1), frame_row(4)
    for column in ("cov_hessian", "cov_censi", "cov_hessian_icp", "cov_censi_icp"):
        np.testing.assert_array_equal(one[column], four[column])
    assert one["n_map_points"] == four["n_map_points"]
    np.testing.assert_array_equal(one["xi_err"][[0, 4, 8]], four["xi_err"][[0, 4, 8]])
    assert not np.allclose(one["xi_err"][1], four["xi_err"][1], atol=1e-6)
    assert np.trace(four["cov_centered"]) > 3 * np.trace(one["cov_centered"])
