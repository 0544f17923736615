"""ICP on shifted voxel grids (neucov.generation.regrid) and the filter's regrid_icp strategy:
the shifted grid against an independent voxel reduction, the offsets' fixed point, and the
strategy's covariance at each ICP result (never at ground truth)."""

from __future__ import annotations

import numpy as np
import pytest
from test_evaluation import DoublingHybrid

from neucov.config import KalmanConfig, build_config
from neucov.datasets import KittiOdometryReader
from neucov.errors import ConfigError
from neucov.evaluation import TableCovariances, evaluate_sequence, make_localizer, motion_input
from neucov.evaluation.strategies import build_strategies
from neucov.generation import grid_mean_pose, regrid_covariance, regrid_offsets
from neucov.generation.localmap import voxel_down_sample
from neucov.generation.regrid import grid_phases
from neucov.icp.factory import make_engine
from neucov.lie import se3_inv, se3_log

CFG = build_config(
    {
        "local_map": {
            "n_prev": 6,
            "n_next": 3,
            "scan_voxel_m": 0.5,
            "edge_policy": "partial",
            "grid_shifts": 3,
        },
        "icp": {"max_iterations": 30},
    }
)


def _centroids(points: np.ndarray, voxel_m: float, origin: np.ndarray) -> np.ndarray:
    """A second voxel reduction: cells [origin + n v, origin + (n + 1) v), their centroids,
    rows sorted."""
    key = np.floor((points - origin) / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    out = np.zeros((len(counts), 3))
    np.add.at(out, inverse.ravel(), points)
    out /= counts[:, None]
    return out[np.lexsort(out.T)]


def _sorted(points: np.ndarray) -> np.ndarray:
    return points[np.lexsort(points.T)]


def test_a_shifted_grid_puts_the_voxel_faces_where_it_says():
    rng = np.random.default_rng(3)
    points = rng.uniform([-7.0, 2.0, -1.0], [9.0, 11.0, 3.0], (5000, 3))
    for voxel in (0.3, 1.0):
        shift = rng.uniform(0, voxel, 3)
        got = _sorted(voxel_down_sample(points, voxel, shift))
        np.testing.assert_allclose(got, _centroids(points, voxel, shift), atol=1e-12)
        # A phase is one modulo the voxel; no shift is Open3D's anchor (min corner - voxel / 2).
        np.testing.assert_allclose(
            _sorted(voxel_down_sample(points, voxel, shift + 3 * voxel)), got, atol=1e-12
        )
        np.testing.assert_allclose(
            _sorted(voxel_down_sample(points, voxel)),
            _centroids(points, voxel, points.min(0) - voxel / 2),
            atol=1e-12,
        )


def test_grid_phases_are_seeded_and_inside_one_voxel():
    a = grid_phases(0, "00", 7, 5, 1.0, 0.3)
    again = grid_phases(0, "00", 7, 5, 1.0, 0.3)
    assert all(
        np.array_equal(x, y)
        for p, q in zip(a, again, strict=True)
        for x, y in zip(p, q, strict=True)
    )
    assert not np.array_equal(a[0][0], grid_phases(0, "00", 8, 5, 1.0, 0.3)[0][0])
    maps, scans = np.array([p[0] for p in a]), np.array([p[1] for p in a])
    assert (maps >= 0).all() and (maps < 1.0).all() and (scans >= 0).all() and (scans < 0.3).all()


@pytest.fixture(scope="module")
def localizer(sim_root):
    return make_localizer(KittiOdometryReader(sim_root, "00"), CFG)


def test_the_grid_mean_is_a_fixed_point_of_the_offsets(localizer):
    """ICP on each shifted grid lands on that grid's own optimum, wherever nearby it starts: from
    the grids' mean pose the offsets average to zero, from the standard grid's result they do
    not (the grids move the optimum by millimetres)."""
    engine = make_engine(CFG.icp, 1)
    moved = []
    for frame in (10, 15, 20):
        T = engine.register(localizer.problem(frame), np.eye(4)[None]).T_map_scan[0]
        offsets = regrid_offsets(localizer.builder, frame, T, engine, 4, seed=0)
        d = offsets.mean(0)
        np.testing.assert_allclose(
            regrid_covariance(offsets), np.outer(d, d) + np.cov(offsets.T, ddof=1) / 4
        )
        T_mean = grid_mean_pose(T, offsets)
        np.testing.assert_allclose(se3_log(se3_inv(T) @ T_mean), d, atol=1e-9)
        again = regrid_offsets(localizer.builder, frame, T_mean, engine, 4, seed=0).mean(0)
        moved.append(np.linalg.norm(d[:3]))
        assert np.linalg.norm(again[:3]) < 0.1 * np.linalg.norm(d[:3]) + 1e-5
    assert max(moved) > 1e-4


def test_regrid_icp_is_the_shifted_grids_at_each_icp_result_plus_part_of_fixed(sim_root, localizer):
    reader = localizer.reader
    frames = list(range(12, 20))
    settings = KalmanConfig(cov_floor_m=0.001, cov_floor_rad=0.0001)
    floor = settings.floor_variances()
    fixed = np.diag([4e-4] * 3 + [1e-6] * 3)
    table = TableCovariances(
        np.array(frames), *(np.zeros((len(frames), 6, 6)),) * 3, train_mean=fixed, n_train=5,
        train_skipped=None,
    )  # fmt: skip
    strategies = build_strategies(["regrid_icp"], "00", frames, table, None, floor, 0.25)
    motion = motion_input(reader, frames, settings)
    r = evaluate_sequence(reader, frames, localizer, motion, strategies, settings).result(
        "regrid_icp"
    )
    engine = localizer.engine
    for k, frame in enumerate(frames):
        T_local = se3_inv(reader.pose(frame)) @ r.measurements[k]
        offsets = regrid_offsets(localizer.builder, frame, T_local, engine, 3, localizer.seed)
        expected = regrid_covariance(offsets) + 0.25 * fixed + np.diag(floor)
        np.testing.assert_allclose(r.measurement_covariances[k], expected, rtol=1e-6, atol=1e-15)
        at_truth = regrid_covariance(
            regrid_offsets(localizer.builder, frame, np.eye(4), engine, 3, localizer.seed)
        )
        assert not np.allclose(r.measurement_covariances[k] - 0.25 * fixed - np.diag(floor),
                               at_truth, rtol=1e-3, atol=0)  # fmt: skip
    no_train = TableCovariances(np.array(frames), *(np.zeros((len(frames), 6, 6)),) * 3)
    (skipped,) = build_strategies(["regrid_icp"], "00", frames, no_train, None, floor)
    assert skipped.skipped and "training" in skipped.skipped
    (skipped,) = build_strategies(["regrid_icp"], "00", frames, table, None, floor, None)
    assert "grid_shifts" in skipped.skipped


def test_generation_stores_the_shifted_grids_at_the_icp_result_of_the_filters_map(sim_root):
    from neucov.generation import ProblemBuilder, icp_result_pose, job

    cfg = build_config({
        "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial",
                      "pose_noise_m": 0.01, "pose_noise_deg": 0.05, "map_draws": 2,
                      "grid_shifts": 3},
        "perturbation": {"regime": "deployment", "n_trials": 4,
                         "sigma_m": [0.02, 0.01, 0.01], "sigma_deg": [0.03, 0.03, 0.03]},
        "icp": {"engine": "fast", "max_iterations": 30},
    })  # fmt: skip
    reader = KittiOdometryReader(sim_root, "00")
    engine = make_engine(cfg.icp, 1)
    row, trials = job.process_frame(
        10, ProblemBuilder(reader, cfg.local_map, cfg.seed), cfg, engine
    )
    T_icp = icp_result_pose(np.asarray(trials[0]["xi_err"]))  # trial 0 runs on draw 0
    fresh = ProblemBuilder(reader, cfg.local_map, cfg.seed)
    expected = regrid_covariance(regrid_offsets(fresh, 10, T_icp, engine, 3, cfg.seed))
    np.testing.assert_allclose(row["cov_regrid_icp"], expected, rtol=1e-9, atol=1e-18)
    # Without grid shifts the column stays empty and the rows' hash is the one before it existed.
    plain = cfg.model_copy(
        update={"local_map": cfg.local_map.model_copy(update={"grid_shifts": 0})}
    )
    row0, _ = job.process_frame(
        10, ProblemBuilder(reader, plain.local_map, cfg.seed), plain, engine
    )
    assert row0["cov_regrid_icp"] is None and plain.result_hash() != cfg.result_hash()
    with pytest.raises(ConfigError, match="grid_shifts"):
        build_config({"local_map": {"grid_shifts": 1}})


class DoublingRegridHybrid(DoublingHybrid):
    """A hybrid on the shifted grids: records what it is given and returns twice it."""

    closed_form_input = "regrid"


def test_a_regrid_hybrid_gets_the_shifted_grids_at_each_icp_result(localizer):
    reader = localizer.reader
    frames = list(range(12, 17))
    settings = KalmanConfig(cov_floor_m=0.001, cov_floor_rad=0.0001)
    floor = settings.floor_variances()
    model = DoublingRegridHybrid()
    strategies = build_strategies(["predicted"], "00", frames, None, model, floor)
    motion = motion_input(reader, frames, settings)
    r = evaluate_sequence(reader, frames, localizer, motion, strategies, settings).result(
        "predicted"
    )
    for k, frame in enumerate(frames):
        T_local = se3_inv(reader.pose(frame)) @ r.measurements[k]
        offsets = regrid_offsets(localizer.builder, frame, T_local, localizer.engine, 3, 0)
        np.testing.assert_allclose(model.seen[frame], regrid_covariance(offsets), rtol=1e-9)
        np.testing.assert_allclose(
            r.measurement_covariances[k], 2 * model.seen[frame] + np.diag(floor), rtol=1e-6
        )
