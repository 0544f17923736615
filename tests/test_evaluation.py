"""Kalman filter evaluation: ICP against prior maps, covariance strategies, metrics, bad inputs.

The simulated drive (2 Hz, 10 m/s, 60 scans: 300 m with a tunnel at frames 8-22, a turn at
26-31 and a field at 35-52) gives real ICP problems with known ground truth; covariance rows come
from neucov.generation.job.process_shard or are written here when the point is the table handling.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from neucov import tables
from neucov.config import KalmanConfig, build_config
from neucov.datasets import ImuRecords, KittiOdometryReader
from neucov.errors import DataError, NeucovError
from neucov.evaluation import (
    STRATEGIES,
    SequenceEvaluation,
    StrategyCovariances,
    StrategyResult,
    evaluate,
    evaluate_sequence,
    imu_extrinsic,
    imu_timeline,
    kf_rows,
    label,
    load_table_covariances,
    make_localizer,
    motion_input,
    read_imu_to_velo,
    results_table,
)
from neucov.evaluation.fusion import to_imu_covariance
from neucov.evaluation.strategies import (
    at_icp_result,
    build_strategies,
    scale_strategy,
)
from neucov.generation import censi_covariance, hessian_covariance
from neucov.generation import job as generate
from neucov.icp.engine import IcpProblem
from neucov.kalman import run_filter, simulate_imu, velocities_from_poses
from neucov.lie import se3_adjoint, se3_exp, se3_inv, se3_log
from neucov.store import CovarianceStore

CFG = build_config(
    {
        "local_map": {"n_prev": 6, "n_next": 3, "scan_voxel_m": 0.5, "edge_policy": "partial"},
        "perturbation": {"n_trials": 8},
        "icp": {"max_iterations": 20},
        "generation": {"store_trials": False},
    }
)
RANGE = (25, 59)  # turn, field and street: degenerate and well-constrained frames


@pytest.fixture(scope="module")
def sim60(tmp_path_factory) -> Path:
    from neucov.sim import SimConfig, simulate_sequence

    root = tmp_path_factory.mktemp("sim60")
    settings = SimConfig(n_scans=60, scan_rate_hz=2.0, speed_mps=10.0, n_beams=32, n_azimuth=512)
    simulate_sequence(root, "00", settings)
    return root


@pytest.fixture(scope="module")
def reader(sim60) -> KittiOdometryReader:
    return KittiOdometryReader(sim60, "00")


@pytest.fixture(scope="module")
def localizer(reader):
    return make_localizer(reader, CFG)


class NoImuReader:
    """A reader without IMU records (like the real KITTI odometry sample), optionally without
    ground truth either."""

    def __init__(self, inner, has_pose: bool = True):
        self._inner, self._has_pose = inner, has_pose
        self.sequence, self.root, self.calib = inner.sequence, inner.root, inner.calib
        self.frames, self.times_s = inner.frames, inner.times_s
        self.poses_world_velo = inner.poses_world_velo
        self.has_scan, self.scan, self.labels = inner.has_scan, inner.scan, inner.labels

    def pose(self, frame: int) -> np.ndarray:
        if not self._has_pose:
            raise DataError("no ground truth", self.root, frame)
        return self._inner.pose(frame)

    def imu(self):
        return None


def write_cov_rows(
    root: Path, sequence: str, covs: dict[int, np.ndarray], split: str = "test"
) -> None:
    """Covariance rows with the given `cov` (and scaled closed-form columns), one file."""
    now = dt.datetime.now(dt.UTC)
    rows = [
        {
            "frame": f, "split": split, "n_trials": 10, "cov": C, "mean": np.zeros(6),
            "cov_centered": C, "cov_hessian": 0.5 * C, "cov_censi": 2.0 * C,
            "regime": "paper", "cov_converged": C, "n_converged": 10, "p_wrong_minimum": 0.0,
            "n_scan_points": 1, "n_map_points": 1, "n_map_scans": 1, "edge_policy": "partial",
            "partial_map": False, "frac_off": 0.0, "mean_fitness": 1.0, "mean_inlier_rmse": 0.0,
            "mean_iterations": 1.0, "engine": "open3d", "config_hash": "h", "seconds": 0.0,
            "created_at": now,
        }
        for f, C in covs.items()
    ]  # fmt: skip
    tables.write(root, "covariances", tables.to_table("covariances", rows, sequence))


def _store(root: Path) -> CovarianceStore:
    return CovarianceStore({"covariances": str(root)})


def _rows(root: Path) -> dict:
    """evaluate()'s keywords for the rows write_cov_rows writes."""
    return {"store": _store(root), "config_hash": "h", "engine_name": "open3d"}


def random_spd(rng, scale: float = 1e-3) -> np.ndarray:
    A = rng.standard_normal((6, 6))
    return scale * (A @ A.T / 6 + 0.1 * np.eye(6))


# -- measurements --------------------------------------------------------------------------


def test_icp_against_the_prior_map_recovers_ground_truth_from_a_wrong_prediction(reader, localizer):
    frame = 56  # street
    T_gt = reader.pose(frame)
    T_pred = T_gt @ se3_exp(np.array([0.3, -0.2, 0.05, 0.0, 0.0, np.radians(1.0)]))
    m = localizer.measure(frame, T_pred)
    err = se3_log(se3_inv(T_gt) @ m.T_world_velo)
    # Measured: 1-2 cm and < 0.1 deg; the prediction was 36 cm and 1 deg off.
    assert np.linalg.norm(err[:3]) < 0.05 and np.degrees(np.linalg.norm(err[3:])) < 0.2
    np.testing.assert_array_equal(m.T_init_world_velo, T_pred)
    assert m.fitness > 0.5


def test_shared_measurements_are_fused_by_every_strategy_and_large_covariances_mean_dead_reckoning(
    reader, localizer
):
    frames = list(range(40, 56))
    motion = motion_input(reader, frames, KalmanConfig())
    assert motion.imu_source == "reader simulated"
    assert motion.extrinsic_source.endswith("calib_imu_to_velo.txt")
    np.testing.assert_array_equal(motion.T_velo_imu, np.eye(4))
    F = len(frames)
    tight = StrategyCovariances("oracle", np.tile(np.diag([1e-8] * 3 + [1e-10] * 3), (F, 1, 1)))
    vague = StrategyCovariances("fixed", np.tile(1e8 * np.eye(6), (F, 1, 1)))
    settings = KalmanConfig()
    ev = evaluate_sequence(reader, frames, localizer, motion, [tight, vague], settings)
    icp = ev.result("icp_only")
    for name in ("oracle", "fixed"):
        np.testing.assert_array_equal(ev.result(name).measurements, icp.measurements)
    # A near-exact measurement (0.1 mm): the filter sits on it, to the first-order update's
    # accuracy (measured 0.2 mm at most).
    np.testing.assert_allclose(ev.result("oracle").poses[:, :3, 3], icp.poses[:, :3, 3], atol=1e-3)
    # A useless one: the filter is the IMU's dead reckoning, computed here without measurements.
    T_gt = np.stack([reader.pose(f) for f in frames])
    # The filter runs in the level frame of the OXTS attitude at frame 0 (gravity along its z).
    L = motion.T_level_world
    assert motion.level_source.startswith("OXTS roll")
    # The simulator knows the truth: its map frame is level, R_map_world = Rz(yaw0) R_level_world.
    info = json.loads((reader.sequence_dir / "sim_info.json").read_text())
    R_map_world = np.asarray(info["T_map_world"])[:3, :3]
    yaw0 = np.arctan2(R_map_world[1, 0], R_map_world[0, 0])
    Rz = np.array([[np.cos(yaw0), -np.sin(yaw0), 0], [np.sin(yaw0), np.cos(yaw0), 0], [0, 0, 1]])
    np.testing.assert_allclose(L[:3, :3], Rz.T @ R_map_world, atol=1e-9)
    assert 1e-4 < np.linalg.norm(se3_log(L)) < np.deg2rad(2)  # the simulator tilts a few tenths
    v0 = velocities_from_poses(T_gt, motion.frame_times_s)[0]
    n_records = len(motion.imu.times_s)
    dead = run_filter(
        L @ T_gt[0], L[:3, :3] @ v0, settings.P_init(), motion.imu,
        np.tile(np.eye(4), (n_records, 1, 1)), [None] * n_records, settings,
    )  # fmt: skip
    dead_world = se3_inv(L) @ dead.poses[motion.rows]
    np.testing.assert_allclose(ev.result("fixed").poses, dead_world, atol=1e-5)
    assert ev.result("fixed").ade_m > 10 * icp.ade_m  # 2 Hz IMU alone drifts; ICP does not
    assert icp.ade_m < 0.05


def world_problem(localizer, reader, frame) -> IcpProblem:
    """The frame's ICP problem with the map moved into the world: the closed form computed on
    it at the measured pose is what a deployed system computes from its map and ICP."""
    problem, T_gt = localizer.problem(frame), reader.pose(frame)
    return IcpProblem(
        problem.scan_points,
        problem.map_points @ T_gt[:3, :3].T + T_gt[:3, 3],
        problem.map_normals @ T_gt[:3, :3].T,
    )


@pytest.mark.parametrize("mode", ["shared", "closed_loop"])
def test_closed_forms_at_the_icp_result_use_the_measured_pose_never_ground_truth(
    reader, localizer, mode
):
    frames = list(range(40, 50))
    settings = KalmanConfig(cov_floor_m=0.0, cov_floor_rad=0.0, measurement_mode=mode)
    motion = motion_input(reader, frames, settings)
    names = ["hessian_icp", "censi_icp"]
    strategies = build_strategies(names, "00", frames, None, None, settings.floor_variances())
    ev = evaluate_sequence(reader, frames, localizer, motion, strategies, settings)
    radius = CFG.icp.max_correspondence_m
    for name, closed_form in zip(names, (hessian_covariance, censi_covariance), strict=True):
        r = ev.result(name)
        for k, frame in enumerate(frames):
            problem, world = localizer.problem(frame), world_problem(localizer, reader, frame)
            expected = closed_form(world, r.measurements[k], radius).cov
            np.testing.assert_allclose(
                r.measurement_covariances[k], expected, rtol=1e-5, atol=1e-14
            )
            at_truth = closed_form(problem, np.eye(4), radius).cov
            assert not np.allclose(r.measurement_covariances[k], at_truth, rtol=1e-3, atol=0)
        assert np.isfinite(r.ade_m) and r.nees is not None
    if mode == "shared":
        icp = ev.result("icp_only")
        np.testing.assert_array_equal(ev.result("hessian_icp").measurements, icp.measurements)


class DoublingHybrid:
    """A hybrid predictor: records the closed form it is given and returns twice it."""

    closed_form_input = "hessian"

    def __init__(self):
        self.seen: dict[int, np.ndarray] = {}

    def predict_at(self, sequence, frame, closed_form):
        self.seen[int(frame)] = np.array(closed_form)
        return 2.0 * closed_form

    def predict(self, sequence, frames):
        raise AssertionError("a hybrid is never asked for predictions from the scans alone")


@pytest.mark.parametrize("mode", ["shared", "closed_loop"])
def test_a_hybrid_model_gets_the_closed_form_at_each_icp_result_never_at_ground_truth(
    reader, localizer, mode
):
    frames = list(range(40, 46))
    settings = KalmanConfig(cov_floor_m=0.0, cov_floor_rad=0.0, measurement_mode=mode)
    motion = motion_input(reader, frames, settings)
    hybrid = DoublingHybrid()
    names = ["hessian_icp", "predicted", "fixed_predicted"]
    strategies = build_strategies(names, "00", frames, None, hybrid, settings.floor_variances())
    assert "each ICP result" in strategies[2].skipped
    ev = evaluate_sequence(reader, frames, localizer, motion, strategies, settings)
    r = ev.result("predicted")
    radius = CFG.icp.max_correspondence_m
    for k, frame in enumerate(frames):
        problem, world = localizer.problem(frame), world_problem(localizer, reader, frame)
        expected = hessian_covariance(world, r.measurements[k], radius).cov
        np.testing.assert_allclose(hybrid.seen[frame], expected, rtol=1e-5, atol=1e-14)
        np.testing.assert_allclose(r.measurement_covariances[k], 2 * expected, rtol=1e-5)
        at_truth = hessian_covariance(problem, np.eye(4), radius).cov
        assert not np.allclose(hybrid.seen[frame], at_truth, rtol=1e-3, atol=0)
    if mode == "shared":
        np.testing.assert_allclose(
            r.measurement_covariances, 2 * ev.result("hessian_icp").measurement_covariances
        )


def test_closed_loop_gives_each_strategy_its_own_measurements(reader, localizer):
    frames = list(range(44, 54))
    motion = motion_input(reader, frames, KalmanConfig())
    F = len(frames)
    a = StrategyCovariances("oracle", np.tile(np.diag([1e-4] * 3 + [1e-6] * 3), (F, 1, 1)))
    b = StrategyCovariances("fixed", np.tile(np.diag([1e2] * 3 + [1e0] * 3), (F, 1, 1)))
    settings = KalmanConfig(measurement_mode="closed_loop")
    ev = evaluate_sequence(reader, frames, localizer, motion, [a, b], settings)
    shared = evaluate_sequence(reader, frames, localizer, motion, [a], KalmanConfig())
    ma, mb = ev.result("oracle").measurements, ev.result("fixed").measurements
    # ICP started from different predictions, so the results differ, but only within ICP's
    # convergence tolerance here (measured 0.9 mm at most): both starts lie in the basin.
    assert not np.array_equal(ma, mb) and np.abs(ma - mb).max() < 0.01
    np.testing.assert_array_equal(ev.result("icp_only").poses, shared.result("icp_only").poses)
    np.testing.assert_allclose(ev.result("oracle").poses, shared.result("oracle").poses, atol=0.02)
    assert ev.measurement_mode == "closed_loop"


# -- strategies from the covariances table -------------------------------------------------


def test_table_strategies_read_the_rows_and_the_fixed_one_is_the_training_mean(
    reader, localizer, tmp_path
):
    rng = np.random.default_rng(1)
    frames = list(range(45, 55))
    covs = {f: random_spd(rng) for f in frames}
    write_cov_rows(tmp_path / "cov", "00", covs)
    train = {f: random_spd(rng, 3e-3) for f in range(5)}
    write_cov_rows(tmp_path / "cov", "01", train, split="train")
    table = load_table_covariances(_store(tmp_path / "cov"), "00", "h", "open3d")
    np.testing.assert_array_equal(table.frames, frames)
    floor = KalmanConfig().floor_variances()
    ev = evaluate(
        reader,
        localizer,
        KalmanConfig(floor_sensitivity=(4.0,)),
        frame_range=(frames[0], frames[-1]),
        store=_store(tmp_path / "cov"),
        config_hash="h",
        engine_name="open3d",
        strategies=["fixed", "fixed_test_mean", "oracle_own_map", "hessian", "censi", "predicted"],
    )
    np.testing.assert_allclose(  # the floor's sensitivity row: the oracle with 4 x the floor
        ev.result("oracle_own_map_floor_x4").measurement_covariances[1],
        covs[46] + 4 * np.diag(floor),
        rtol=1e-12,
    )
    mean = np.mean([covs[f] for f in frames], axis=0) + np.diag(floor)
    np.testing.assert_allclose(
        ev.result("fixed_test_mean").measurement_covariances[3], mean, rtol=1e-12
    )
    train_mean = np.mean(list(train.values()), axis=0) + np.diag(floor)
    np.testing.assert_allclose(
        ev.result("fixed").measurement_covariances[3], train_mean, rtol=1e-12
    )
    np.testing.assert_allclose(
        ev.result("censi").measurement_covariances[2], 2 * covs[47] + np.diag(floor), rtol=1e-12
    )
    assert ev.result("predicted").skipped == "no covariance predictor (model) given"
    other = load_table_covariances(_store(tmp_path / "cov"), "00", "other", "open3d")
    assert len(other.frames) == 0
    ev2 = evaluate(reader, localizer, frame_range=(44, 50), **_rows(tmp_path / "cov"),
                   strategies=["oracle_own_map", "fixed", "fixed_test_mean"])  # fmt: skip
    assert "1 of 7 measured frames have no covariance row (first [44])" in (
        ev2.result("oracle_own_map").skipped
    )
    assert ev2.result("fixed").skipped is None and ev2.result("fixed_test_mean").skipped is None


def test_a_covariance_that_is_not_positive_definite_names_strategy_sequence_and_frame(
    reader, localizer, tmp_path
):
    rng = np.random.default_rng(2)
    covs = {f: random_spd(rng) for f in range(45, 50)}
    covs[47] = np.diag([1e-3, 1e-3, 1e-3, 1e-5, 1e-5, -1e-2])
    write_cov_rows(tmp_path / "cov", "00", covs)
    with pytest.raises(
        DataError, match=r"frame 47: strategy 'oracle_own_map', sequence 00: .*not positive"
    ):
        evaluate(reader, localizer, frame_range=(45, 49), **_rows(tmp_path / "cov"),
                 strategies=["oracle_own_map"])  # fmt: skip
    # The floor turns a numerically singular (PSD) Monte Carlo covariance into a usable one.
    covs[47] = np.zeros((6, 6))
    write_cov_rows(tmp_path / "cov2", "00", covs)  # covariance rows are never replaced
    ok = evaluate(reader, localizer, frame_range=(45, 49), **_rows(tmp_path / "cov2"),
                  strategies=["oracle_own_map"])  # fmt: skip
    assert np.isfinite(ok.result("oracle_own_map").ade_m)
    strict = KalmanConfig(cov_floor_m=0.0, cov_floor_rad=0.0)
    with pytest.raises(DataError, match="frame 47: strategy 'oracle_own_map'"):
        evaluate(reader, localizer, frame_range=(45, 49), **_rows(tmp_path / "cov2"),
                 strategies=["oracle_own_map"], settings=strict)  # fmt: skip


class TablePredictor:
    """Predicts what the covariances table holds (a perfect model)."""

    def __init__(self, root: Path, config_hash: str = "h", engine: str = "open3d"):
        self.root, self.config_hash, self.engine = root, config_hash, engine

    def predict(self, sequence, frames):
        table = load_table_covariances(_store(self.root), sequence, self.config_hash, self.engine)
        index = {int(f): i for i, f in enumerate(table.frames)}
        return table.cov[[index[f] for f in frames]]


class BrokenPredictor:
    def predict(self, sequence, frames):
        raise RuntimeError("CUDA out of memory")


def test_a_perfect_predictor_matches_the_oracle_and_a_failing_one_is_a_clear_error(
    reader, localizer, tmp_path
):
    rng = np.random.default_rng(3)
    write_cov_rows(tmp_path / "cov", "00", {f: random_spd(rng) for f in range(45, 52)})
    kw = dict(frame_range=(45, 51), **_rows(tmp_path / "cov"))
    ev = evaluate(reader, localizer, strategies=["oracle_own_map", "predicted"],
                  predictor=TablePredictor(tmp_path / "cov"), **kw)  # fmt: skip
    np.testing.assert_array_equal(ev.result("predicted").poses, ev.result("oracle_own_map").poses)
    with pytest.raises(NeucovError, match="predictor BrokenPredictor failed .*CUDA out of memory"):
        evaluate(reader, localizer, strategies=["predicted"], predictor=BrokenPredictor(), **kw)

    class WrongShape:
        def predict(self, sequence, frames):
            return np.eye(6)

    with pytest.raises(DataError, match=r"'predicted', sequence 00: expected covariances \(7, 6"):
        evaluate(reader, localizer, strategies=["predicted"], predictor=WrongShape(), **kw)


def test_a_filter_fed_with_covariances_of_another_regime_is_refused(reader, localizer, tmp_path):
    from neucov.generation import RegimeMismatchError

    rng = np.random.default_rng(4)
    write_cov_rows(tmp_path / "cov", "00", {f: random_spd(rng) for f in range(45, 50)})
    kw = dict(frame_range=(45, 49), **_rows(tmp_path / "cov"))
    with pytest.raises(RegimeMismatchError, match="covariances table .*'deployment'"):
        evaluate(reader, localizer, strategies=["oracle_own_map"], regime="deployment", **kw)
    ok = evaluate(reader, localizer, strategies=["oracle_own_map"], regime="paper", **kw)
    assert np.isfinite(ok.result("oracle_own_map").ade_m)

    class PaperModel(TablePredictor):
        regime = "paper"
        model_uri = "models:/m/1"

    with pytest.raises(RegimeMismatchError, match="model models:/m/1 .*'deployment'"):
        evaluate(reader, localizer, strategies=["predicted"], regime="deployment",
                 predictor=PaperModel(tmp_path / "cov"), frame_range=(45, 49))  # fmt: skip


# -- motion model ----------------------------------------------------------------------------


def test_without_reader_imu_the_motion_model_is_simulated_from_ground_truth(reader):
    frames = list(range(10, 20))
    settings = KalmanConfig(sim_imu_accel_noise_mps2=0.1)
    motion = motion_input(NoImuReader(reader), frames, settings, seed=5)
    assert motion.imu_source == "ground truth"
    T = np.stack([reader.pose(f) for f in frames])
    expected = simulate_imu(T, reader.times_s[frames], 0.1, 0.002, seed=5, gravity=9.80665)
    np.testing.assert_array_equal(motion.imu.accel_mps2, expected.accel_mps2)
    np.testing.assert_array_equal(motion.imu.frames, frames)


def test_imu_records_off_the_scan_times_are_held_until_the_next_one():
    # 100 Hz records 3 ms after the scans: each scan time gets a copy of the record before it.
    t = 0.003 + np.arange(60) / 100.0
    values = np.arange(60, dtype=float)[:, None] * [1.0, 2.0, 3.0]
    records = ImuRecords(t, values, -values, np.zeros(60, dtype=int), "oxts")
    frames, frame_times = [3, 4, 5, 6], np.array([0.1, 0.2, 0.3, 0.4])
    imu, rows = imu_timeline(records, frames, frame_times)
    np.testing.assert_allclose(imu.times_s[rows], frame_times)
    assert np.all(np.diff(imu.times_s) > 0)
    assert imu.times_s[0] == pytest.approx(0.1) and imu.times_s[-1] == pytest.approx(0.4)
    # Scan 0.1 s holds the record of 0.093 s (index 9); 0.103 s is the next row.
    np.testing.assert_array_equal(imu.accel_mps2[rows], values[[9, 19, 29, 39]])
    np.testing.assert_array_equal(imu.accel_mps2[rows[0] + 1], values[10])
    np.testing.assert_array_equal(imu.gyro_radps[rows], -values[[9, 19, 29, 39]])
    assert len(imu.times_s) == 4 + 30  # the scans and the records between the first and last
    np.testing.assert_array_equal(imu.frames[rows], frames)
    np.testing.assert_array_equal(imu.frames[rows[1] - 1], 3)  # 0.193 s belongs to frame 3
    # Records that start after the first scan, or stop before the last, do not cover the span.
    assert imu_timeline(records, frames, frame_times - 0.1) is None
    assert imu_timeline(records, frames, frame_times + 0.3) is None
    # Records on the scan times, one per scan: the timeline is the records themselves.
    same = ImuRecords(frame_times, values[:4], values[:4], np.asarray(frames), "oxts")
    imu, rows = imu_timeline(same, frames, frame_times)
    np.testing.assert_array_equal(rows, np.arange(4))
    np.testing.assert_array_equal(imu.times_s, frame_times)


def test_no_imu_and_no_ground_truth_is_a_clear_error(reader, localizer):
    with pytest.raises(DataError, match="has no IMU records for frames 10..19 and no ground truth"):
        motion_input(NoImuReader(reader, has_pose=False), list(range(10, 20)), KalmanConfig())


def test_extrinsic_file_is_read_from_the_sequence_or_the_raw_drive(kitti_root, tmp_path):
    kitti = KittiOdometryReader(kitti_root, "00")
    T, source = imu_extrinsic(kitti)
    assert source == "assumed identity" and np.array_equal(T, np.eye(4))
    # KITTI raw keeps calib_imu_to_velo.txt in the date folder of the drive (00: 2011_10_03).
    date = tmp_path / "raw" / "2011_10_03"
    date.mkdir(parents=True)
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    text = "calib_time: x\nR: " + " ".join(map(str, R.ravel())) + "\nT: -0.8 0.3 -1.1\n"
    (date / "calib_imu_to_velo.txt").write_text(text)
    T, source = imu_extrinsic(kitti, tmp_path / "raw")
    np.testing.assert_allclose(T[:3, :3], R)
    np.testing.assert_allclose(T[:3, 3], [-0.8, 0.3, -1.1])
    assert source.endswith("2011_10_03/calib_imu_to_velo.txt")
    (date / "calib_imu_to_velo.txt").write_text("R: 1 0 0 0 2 0 0 0 1\nT: 0 0 0\n")
    with pytest.raises(DataError, match="R is not a rotation"):
        read_imu_to_velo(date / "calib_imu_to_velo.txt")


def test_measurement_covariance_moves_to_the_imu_frame_as_the_samples_do():
    rng = np.random.default_rng(4)
    T_velo_imu = se3_exp(np.array([0.8, -0.3, 1.1, 0.1, -0.2, 0.3]))
    Sigma = random_spd(rng, 1e-4)
    n = rng.multivariate_normal(np.zeros(6), Sigma, size=20000)
    # T_meas @ T_velo_imu = (T_true @ T_velo_imu) Exp(m): m = log(T_imu_velo Exp(n) T_velo_imu).
    m = se3_log(se3_inv(T_velo_imu) @ se3_exp(n) @ T_velo_imu)
    np.testing.assert_allclose(m, n @ se3_adjoint(se3_inv(T_velo_imu)).T, atol=1e-12)
    C = to_imu_covariance(Sigma, T_velo_imu)
    np.testing.assert_allclose(np.cov(m.T), C, rtol=0.05, atol=0.05 * np.abs(C).max())


def test_kalman_settings_reject_unknown_settings():
    assert build_config({"kalman": {}}).kalman == KalmanConfig()
    with pytest.raises(NeucovError, match=r"kalman\.gyro_noise: unknown key"):
        build_config({"kalman": {"gyro_noise": 1.0}})
    with pytest.raises(NeucovError, match=r"kalman\.measurement_mode"):
        build_config({"kalman": {"measurement_mode": "open_loop"}})
    with pytest.raises(NeucovError, match=r"kalman\.strategies"):
        build_config({"kalman": {"strategies": ["fixed", "guess"]}})


# -- end to end on generated rows ----------------------------------------------------------


@pytest.mark.slow
def test_oracle_beats_the_fixed_mean_on_generated_covariances(reader, localizer, tmp_path, capsys):
    roots = {name: tmp_path / name for name in generate.TABLES}
    frames = tuple(range(RANGE[0], RANGE[1] + 1))
    shard = generate.Shard("00", frames, ("test",) * len(frames))
    report = generate.process_shard(reader, shard, CFG, roots)
    assert report.done == len(frames)
    ev = evaluate(
        reader,
        localizer,
        frame_range=RANGE,
        strategies=STRATEGIES,
        store=_store(roots["covariances"]),
        config_hash=CFG.result_hash(),
        engine_name=CFG.icp.engine,
        predictor=TablePredictor(roots["covariances"], CFG.result_hash(), CFG.icp.engine),
    )
    table = results_table([ev])
    with capsys.disabled():
        print("\n" + table)
    ade = {r.strategy: r.ade_m for r in ev.results}
    # Measured (8 trials, frames 25-59): ICP only 0.014, fixed 0.95, oracle 0.036 m. The field's
    # Monte Carlo covariances are metres wide (a 1 m / 5 deg start often ends in a wrong
    # minimum), so their mean makes the filter ignore ICP everywhere and drift with the 2 Hz IMU;
    # the per-frame oracle only distrusts the field frames.
    assert ade["oracle_own_map"] < ade["fixed_test_mean"]
    assert ade["predicted"] == ade["oracle_own_map"]
    # The mean of a perfect predictor's covariances is the table's mean: the paper's two
    # readings of "fixed" agree when the predictor is perfect.
    assert ade["fixed_predicted"] == pytest.approx(ade["fixed_test_mean"], rel=1e-9)
    # Every row here is a test row: the deployable fixed covariance has nothing to read; the
    # trials were not stored, the model carries no initial weights and the maps no grid shifts.
    skipped = {r.strategy for r in ev.results if r.skipped is not None}
    assert skipped == {"fixed", "untrained", "oracle_other_draws", "regrid_icp"}
    for r in ev.results[1:]:
        if r.skipped is None:
            assert r.nees is not None and np.isfinite(r.nees.mean_nees) and r.nis.n_steps == 35
    rows = kf_rows(ev, "abc", model_uri="models:/m@champion")
    assert [r["strategy"] for r in rows] == ["icp_only", *STRATEGIES]
    # At the ICP result the closed forms are what a deployed system has; at ground truth they
    # are a reference. ICP ends within centimetres of the truth here, so the two agree closely.
    assert ade["hessian_icp"] == pytest.approx(ade["hessian"], rel=0.2)
    tables.to_table("kf_results", rows)  # fits the schema
    assert f"| 00 | {label('oracle_own_map')} |" in table and "0.05609 / 0.05321" in table


# -- plots ----------------------------------------------------------------------------------


def _evaluation_with(C: np.ndarray, T_gt: np.ndarray) -> SequenceEvaluation:
    F = len(T_gt)
    result = StrategyResult(
        "oracle", poses=T_gt, pose_covariances=np.tile(C, (F, 1, 1)),
        measurement_covariances=np.tile(C, (F, 1, 1)), ade_m=0.0, fde_m=0.0,
    )  # fmt: skip
    return SequenceEvaluation(
        "00", np.arange(F), np.arange(F) * 0.5, T_gt, np.ones(F, bool),
        (replace(result, strategy="icp_only"), result), "reader oxts", "assumed identity",
        "shared", 0.0,
    )  # fmt: skip


def test_ellipses_are_the_world_frame_two_sigma_bounds(tmp_path):
    from neucov.evaluation.trajectory_plots import plot_evaluation, world_xy_covariances
    from neucov.kalman import covariance_ellipse

    C = np.diag([4.0, 1.0, 1.0, 1e-4, 1e-4, 1e-4])
    pts = covariance_ellipse(C[:2, :2], n_sigma=2.0, n=400)
    np.testing.assert_allclose(np.abs(pts).max(axis=0), [4.0, 2.0], rtol=1e-3)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # yaw 90 deg: scan x is world y
    T[:, 0, 3] = np.arange(5) * 5.0
    ev = _evaluation_with(C, T)
    np.testing.assert_allclose(
        world_xy_covariances(ev, "oracle"), np.tile(np.diag([1.0, 4.0]), (5, 1, 1))
    )
    paths = plot_evaluation(ev, tmp_path / "plots")
    assert [p.name for p in paths] == [
        "kf-00-trajectories.png", "kf-00-position-error.png", "kf-00-ellipses-oracle.png"
    ]  # fmt: skip
    assert all(p.read_bytes()[:4] == b"\x89PNG" and p.stat().st_size > 5000 for p in paths)


@pytest.mark.slow
def test_icp_localisation_on_real_kitti_matches_the_papers_scale(kitti_root):
    kitti = KittiOdometryReader(kitti_root, "00")
    cfg = build_config(
        {"local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
         "icp": {"max_iterations": 20}}
    )  # fmt: skip
    frames = list(range(10, 31))
    # The sample has no OXTS: simulated from ground truth.
    motion = motion_input(kitti, frames, KalmanConfig())
    assert motion.imu_source == "ground truth" and motion.extrinsic_source == "assumed identity"
    C = np.tile(np.diag([0.02**2] * 3 + [0.002**2] * 3), (len(frames), 1, 1))
    ev = evaluate_sequence(
        kitti, frames, make_localizer(kitti, cfg), motion, [StrategyCovariances("fixed", C)]
    )
    # Measured on frames 0-40: ICP only 0.041 / 0.054 m (the paper's ICP only: 0.056 / 0.053 m
    # on its sequence); the filter with a fixed 2 cm / 0.1 deg covariance 0.045 / 0.022 m.
    assert ev.result("icp_only").ade_m < 0.08
    assert ev.result("fixed").ade_m < 0.08 and np.isfinite(ev.result("fixed").nis.mean_nees)


def test_a_covariance_scale_multiplies_the_covariances_before_the_floor():
    from types import SimpleNamespace

    C = np.stack([np.diag([1e-4] * 3 + [1e-6] * 3) * (k + 1) for k in range(3)])
    floor = np.array([4e-6] * 3 + [4e-8] * 3)
    given = StrategyCovariances("fixed", C + np.diag(floor))
    scaled = scale_strategy(given, 0.25, "00", [0, 1, 2], floor)
    np.testing.assert_allclose(scaled.covariances, 0.25 * C + np.diag(floor))
    assert scale_strategy(given, 1.0, "00", [0, 1, 2], floor) is given
    online = StrategyCovariances("hessian_icp", None, at_icp_result="hessian", floor=floor)
    got = at_icp_result(
        scale_strategy(online, 0.25, "00", [7], floor),
        lambda measurement, method: C[1],
        "00",
        SimpleNamespace(frame=7),
    )
    np.testing.assert_allclose(got, 0.25 * C[1] + np.diag(floor))
    with pytest.raises(NeucovError, match="scale"):
        scale_strategy(given, 0.0, "00", [0, 1, 2], floor)
