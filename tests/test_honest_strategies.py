"""What the table-based strategies may read: the honest oracle never uses the filter's own map
draw, the deployable fixed covariance reads only training rows, the model strategies apply the
model's calibration, and the gap shares are the closed form. Tables are real Delta tables in
tmp; no ICP runs here."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from neucov import tables
from neucov.draws import map_draw
from neucov.evaluation.headroom import gap_share, gap_shares
from neucov.evaluation.strategies import build_strategies, load_table_covariances
from neucov.store import CovarianceStore

FRAMES = [10, 11, 12, 13]
N_TRIALS, DRAWS = 12, 3  # 4 trials per draw


def _cov_row(frame: int, C: np.ndarray, split: str) -> dict:
    return {
        "frame": frame, "split": split, "n_trials": N_TRIALS, "cov": C, "mean": np.zeros(6),
        "cov_centered": C, "cov_hessian": C, "cov_censi": C, "regime": "deployment",
        "cov_converged": C, "n_converged": N_TRIALS, "p_wrong_minimum": 0.0, "n_scan_points": 1,
        "n_map_points": 1, "n_map_scans": 1, "edge_policy": "partial", "partial_map": False,
        "frac_off": 0.0, "mean_fitness": 1.0, "mean_inlier_rmse": 0.0, "mean_iterations": 1.0,
        "engine": "fast", "config_hash": "h", "seconds": 0.0,
        "created_at": dt.datetime.now(dt.UTC),
    }  # fmt: skip


def _uncentred(xi: np.ndarray) -> np.ndarray:
    return xi.T @ xi / (len(xi) - 1)


def _write(root: Path, errors: dict[int, np.ndarray], train: dict[int, np.ndarray]) -> None:
    """Sequence 00 (test): trials of each frame and its row with Y over all of them, the
    generator's estimator; sequence 01 (train): rows with the given covariances."""
    trials = [
        {"frame": f, "trial": i, "xi_init": np.zeros(6), "xi_err": xi[i], "fitness": 1.0,
         "inlier_rmse": 0.0, "iterations": 3, "engine": "fast", "config_hash": "h"}
        for f, xi in errors.items() for i in range(len(xi))
    ]  # fmt: skip
    tables.write(root / "trials", "trials", tables.to_table("trials", trials, "00"))
    rows = [_cov_row(f, _uncentred(xi), "test") for f, xi in errors.items()]
    tables.write(root / "cov", "covariances", tables.to_table("covariances", rows, "00"))
    rows = [_cov_row(f, C, "train") for f, C in train.items()]
    tables.write(root / "cov", "covariances", tables.to_table("covariances", rows, "01"))


def _strategies(root: Path, names, predictor=None, floor=None) -> dict:
    store = CovarianceStore({"covariances": str(root / "cov"), "trials": str(root / "trials")})
    table = load_table_covariances(store, "00", "h", "fast", map_draws=DRAWS)
    built = build_strategies(names, "00", FRAMES, table, predictor, floor)
    return {s.name: s for s in built}


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    errors = {f: rng.normal(0, 0.01, (N_TRIALS, 6)) for f in FRAMES}
    train = {f: np.diag(rng.uniform(1e-5, 1e-4, 6)) for f in range(3)}
    return errors, train


def test_the_honest_oracle_never_reads_the_filters_own_map_draw(data, tmp_path):
    errors, train = data
    names = ["oracle_own_map", "oracle_other_draws"]
    _write(tmp_path / "a", errors, train)
    a = _strategies(tmp_path / "a", names)
    # Closed form: trial i ran on draw i mod 3; the honest Y is over the trials off draw 0.
    off = map_draw(np.arange(N_TRIALS), DRAWS) != 0
    for k, f in enumerate(FRAMES):
        np.testing.assert_allclose(
            a["oracle_other_draws"].covariances[k], _uncentred(errors[f][off]), rtol=1e-12
        )
        np.testing.assert_allclose(
            a["oracle_own_map"].covariances[k], _uncentred(errors[f]), rtol=1e-12
        )
    # Corrupt every draw-0 trial (the rows then hold the Y of the corrupted trials, as the
    # generator would have written): only the own-map oracle moves.
    corrupted = {f: np.where(off[:, None], xi, 100.0 * xi + 0.5) for f, xi in errors.items()}
    _write(tmp_path / "b", corrupted, train)
    b = _strategies(tmp_path / "b", names)
    np.testing.assert_array_equal(
        b["oracle_other_draws"].covariances, a["oracle_other_draws"].covariances
    )
    assert not np.allclose(b["oracle_own_map"].covariances, a["oracle_own_map"].covariances)


def test_one_map_draw_leaves_no_honest_oracle(data, tmp_path):
    errors, train = data
    _write(tmp_path, errors, train)
    store = CovarianceStore(
        {"covariances": str(tmp_path / "cov"), "trials": str(tmp_path / "trials")}
    )
    table = load_table_covariances(store, "00", "h", "fast", map_draws=1)
    (s,) = build_strategies(["oracle_other_draws"], "00", FRAMES, table, None)
    assert s.covariances is None and "one map draw" in s.skipped


def test_fixed_reads_only_the_training_rows(data, tmp_path):
    errors, train = data
    names = ["fixed", "fixed_test_mean"]
    _write(tmp_path / "a", errors, train)
    a = _strategies(tmp_path / "a", names)
    np.testing.assert_allclose(
        a["fixed"].covariances, np.tile(np.mean(list(train.values()), axis=0), (4, 1, 1))
    )
    # A test row changes: fixed stays, the test drive's own mean moves.
    bigger = {**errors, 12: 10 * errors[12]}
    _write(tmp_path / "b", bigger, train)
    b = _strategies(tmp_path / "b", names)
    np.testing.assert_array_equal(b["fixed"].covariances, a["fixed"].covariances)
    assert not np.allclose(b["fixed_test_mean"].covariances, a["fixed_test_mean"].covariances)
    # A training row changes: fixed moves.
    _write(tmp_path / "c", errors, {**train, 1: 4 * train[1]})
    c = _strategies(tmp_path / "c", names)
    assert not np.allclose(c["fixed"].covariances, a["fixed"].covariances)
    np.testing.assert_array_equal(
        c["fixed_test_mean"].covariances, a["fixed_test_mean"].covariances
    )


class ScaledModel:
    """Predicts fixed covariances; carries a calibration scale and an untrained twin."""

    def __init__(self, C: np.ndarray, scale: float, untrained=None):
        self.C, self.calibration_scale, self.untrained = C, scale, untrained

    def predict(self, sequence, frames):
        return np.tile(self.C, (len(frames), 1, 1))


def test_model_strategies_apply_the_calibration_and_the_untrained_twin(data, tmp_path):
    errors, train = data
    _write(tmp_path, errors, train)
    C = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 2e-6, 3e-6])
    floor = np.full(6, 1e-7)
    model = ScaledModel(C, 2.5, untrained=ScaledModel(3 * C, 0.5))
    names = ["predicted", "predicted_uncalibrated", "untrained", "fixed_predicted"]
    s = _strategies(tmp_path, names, model, floor)
    np.testing.assert_allclose(s["predicted"].covariances[0], 2.5 * C + np.diag(floor))
    np.testing.assert_allclose(s["predicted_uncalibrated"].covariances[0], C + np.diag(floor))
    np.testing.assert_allclose(s["untrained"].covariances[0], 1.5 * C + np.diag(floor))
    np.testing.assert_allclose(s["fixed_predicted"].covariances[0], 2.5 * C + np.diag(floor))
    bare = _strategies(tmp_path, ["untrained"], ScaledModel(C, 1.0))
    assert "no initial weights" in bare["untrained"].skipped


STRATS = ("fixed", "oracle_other_draws", "predicted", "oracle_own_map")


def test_gap_shares_are_the_closed_form_over_paired_runs():
    rows = [
        {"strategy": s, "ade_m": a, "sequence": q, "seed": 0, "skipped_reason": None}
        for q, ades in (("05", (1.2, 1.0, 1.1, 0.2)), ("06", (1.4, 0.8, 1.3, 0.5)))
        for s, a in zip(STRATS, ades, strict=True)
    ]  # fmt: skip
    rows.append(
        {"strategy": "predicted", "ade_m": 9.0, "sequence": "07", "seed": 0, "skipped_reason": None}
    )  # fmt: skip  (no fixed there: not paired)
    shares = gap_shares(rows)
    fixed, top, pred = (1.2 + 1.4) / 2, (1.0 + 0.8) / 2, (1.1 + 1.3) / 2
    assert shares["predicted"].share == pytest.approx((fixed - pred) / (fixed - top))
    assert shares["predicted"].n_runs == 2
    assert shares["fixed"].share == 0.0 and shares["oracle_other_draws"].share == 1.0
    assert shares["oracle_own_map"].share > 1.0
    assert np.isnan(gap_share(1.0, 1.0, 1.0))  # no gap: nothing to share


def test_filter_draw_targets_are_the_trials_on_the_filters_map_and_test_keeps_y(tmp_path):
    """train.target filter_draw: training and validation scans are fitted to their trials on
    draw 0 (trial i on draw i mod map_draws), never to the other draws'; the test split keeps
    the table's Y, which Table 2 scores against."""
    from neucov.config import build_config
    from neucov.learning.data import SplitData, TrainingData
    from neucov.learning.fit import filter_draw_targets
    from neucov.learning.trainset import SkipReport

    cfg = build_config({
        "local_map": {"pose_noise_m": 0.01, "map_draws": DRAWS},
        "icp": {"engine": "fast"}, "train": {"target": "filter_draw"},
    })  # fmt: skip
    h = cfg.result_hash()
    rng = np.random.default_rng(4)
    errors = {f: rng.normal(0, 0.01, (N_TRIALS, 6)) for f in FRAMES}
    trials = [
        {"frame": f, "trial": i, "xi_init": np.zeros(6), "xi_err": xi[i], "fitness": 1.0,
         "inlier_rmse": 0.0, "iterations": 3, "engine": "fast", "config_hash": h}
        for f, xi in errors.items() for i in range(len(xi))
    ]  # fmt: skip
    tables.write(tmp_path / "trials", "trials", tables.to_table("trials", trials, "00"))
    split_of = {10: "train", 11: "train", 12: "val", 13: "test"}
    rows = [{**_cov_row(f, _uncentred(xi), split_of[f]), "config_hash": h}
            for f, xi in errors.items()]  # fmt: skip
    tables.write(tmp_path / "cov", "covariances", tables.to_table("covariances", rows, "00"))
    store = CovarianceStore(
        {"covariances": str(tmp_path / "cov"), "trials": str(tmp_path / "trials")}
    )
    splits = {
        s: SplitData(s, store.rows(h, "fast", split=s), None) for s in ("train", "val", "test")
    }
    data = TrainingData(splits, {s: SkipReport() for s in splits}, h)
    out = filter_draw_targets(store, cfg, data)
    own = map_draw(np.arange(N_TRIALS), DRAWS) == 0
    for split in ("train", "val"):
        for t in out[split].targets:
            np.testing.assert_allclose(t.Y, _uncentred(errors[t.frame][own]), rtol=1e-12)
            assert not np.allclose(t.Y, _uncentred(errors[t.frame]))
    np.testing.assert_allclose(out["test"].Y[0], _uncentred(errors[13]), rtol=1e-12)
    without = CovarianceStore({"covariances": str(tmp_path / "cov")})
    with pytest.raises(Exception, match="trials"):
        filter_draw_targets(without, cfg, data)
