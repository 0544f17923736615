"""Training data: the adjoint augmentation against the Monte Carlo pipeline on a moved problem,
the paper's weighted sampling, scan reduction, and bad input (no split column, a missing scan,
a non-finite target)."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest

from neucov import tables
from neucov.datasets import KittiOdometryReader
from neucov.errors import DataError
from neucov.learning.data import (
    ScanPreparer,
    epoch_indices,
    fixed_size,
    load_training_data,
    voxel_reduce,
)
from neucov.learning.trainset import (
    augment,
    load_targets,
    random_planar_transform,
    sampling_weights,
)
from neucov.lie import se3_adjoint, se3_exp
from neucov.store import CovarianceStore


def _random_cov(rng: np.random.Generator) -> np.ndarray:
    A = rng.standard_normal((6, 6)) * np.exp(rng.uniform(-6, 0, 6))
    return A @ A.T + 1e-8 * np.eye(6)


def write_covariances(root, rows_spec, drop_split: bool = False):
    """A covariances table of (sequence, frame, split, Y) rows, as `neucov generate` writes it."""
    now = dt.datetime.now(dt.UTC)
    by_seq: dict[str, list[dict]] = {}
    for seq, frame, split, Y in rows_spec:
        by_seq.setdefault(seq, []).append(
            {
                "frame": frame, "split": split, "n_trials": 12, "cov": Y, "mean": np.zeros(6),
                "cov_centered": Y, "cov_hessian": Y, "cov_censi": Y, "n_scan_points": 100,
                "regime": "paper", "cov_converged": Y, "n_converged": 12, "p_wrong_minimum": 0.0,
                "n_map_points": 100, "n_map_scans": 6, "edge_policy": "partial",
                "partial_map": False, "frac_off": 0.0, "mean_fitness": 1.0,
                "mean_inlier_rmse": 0.1, "mean_iterations": 5.0, "engine": "open3d",
                "config_hash": "h", "seconds": 1.0, "created_at": now,
            }
        )  # fmt: skip
    for seq, rows in by_seq.items():
        table = tables.to_table("covariances", rows, seq)
        if drop_split:  # a table some other tool wrote, without the split column
            from deltalake import write_deltalake

            write_deltalake(
                str(root), table.drop_columns(["split"]), partition_by=["sequence"], mode="append"
            )
        else:
            tables.write(root, "covariances", table, {"config_hash": "h"})


def test_augmentation_matches_monte_carlo_on_the_moved_problem(sim_root):
    """Moving scan and map by T and the initial perturbations by the adjoint (xi' = Ad_T xi)
    gives the Monte Carlo covariance Ad_T Y Ad_T^T, which is what `augment` returns."""
    from neucov.generation.localmap import (
        LocalMapConfig,
        build_local_map,
        local_map_frames,
        voxel_down_sample,
    )
    from neucov.generation.montecarlo import run_trials
    from neucov.generation.perturb import sample_perturbations
    from neucov.icp.engine import IcpConfig, IcpProblem
    from neucov.icp.open3d_engine import Open3dEngine

    reader = KittiOdometryReader(sim_root, "00")
    k = 12
    frames = local_map_frames(k, list(reader.frames), 4, 2, "partial")
    scans = {f: reader.scan(f).points_velo for f in frames}
    poses = {f: reader.pose(f) for f in [k, *frames]}
    settings = LocalMapConfig(n_prev=4, n_next=2, edge_policy="partial")
    lmap = build_local_map(k, scans, poses, frames, settings)
    scan = voxel_down_sample(reader.scan(k).points_velo, 0.5)
    xi = sample_perturbations(0, "00", k, 16, (1.0, 1.0, 1.0), (5.0, 5.0, 5.0))
    engine = Open3dEngine(IcpConfig(max_correspondence_m=1.0, max_iterations=30))
    base = run_trials(IcpProblem(scan, lmap.points, lmap.normals), engine, xi)

    T = random_planar_transform(np.random.default_rng(3), 5.0, math.pi)
    R, t = T[:3, :3], T[:3, 3]
    moved_problem = IcpProblem(scan @ R.T + t, lmap.points @ R.T + t, lmap.normals @ R.T)
    Ad = se3_adjoint(T)
    # exp(Ad_T xi) = T exp(xi) T^-1: the same physical start in the moved frame.
    np.testing.assert_allclose(se3_exp(xi[0] @ Ad.T), T @ se3_exp(xi[0]) @ np.linalg.inv(T),
                               atol=1e-12)  # fmt: skip
    moved = run_trials(moved_problem, engine, xi @ Ad.T)

    Y, Y_moved = base.estimate.cov, moved.estimate.cov
    _, Y_aug = augment(scan, Y, T)
    scale = np.sqrt(np.outer(np.diag(Y_aug), np.diag(Y_aug)))
    # Within noise: the runs differ only where ICP's relative-change criteria stop an iteration
    # earlier or later; 16 trials estimate a covariance to about sqrt(2 / 16) = 35 %.
    rel = np.abs(Y_moved - Y_aug) / scale
    assert rel.max() < 0.05, rel
    # Trial by trial too: the moved errors are the adjoint of the original ones.
    err = np.linalg.norm(moved.xi_err - base.xi_err @ Ad.T, axis=1)
    assert np.median(err) < 0.01 * np.median(np.linalg.norm(base.xi_err, axis=1)), err
    # The covariance did change: Y itself is far from the moved one.
    assert np.abs(Y - Y_moved).max() / scale.max() > 0.3


def test_augment_moves_points_and_is_a_group_action():
    rng = np.random.default_rng(0)
    Y = _random_cov(rng)
    pts = rng.standard_normal((50, 3)) * 10
    A, B = (random_planar_transform(rng, 3.0, math.pi) for _ in range(2))
    p1, Y1 = augment(*augment(pts, Y, A), B)
    p2, Y2 = augment(pts, Y, B @ A)
    np.testing.assert_allclose(p1, p2, atol=1e-12)
    np.testing.assert_allclose(Y1, Y2, rtol=1e-10, atol=1e-15)
    # Planar: z and the roll/pitch-yaw structure stay planar (yaw only about z).
    assert np.allclose(A[2], [0, 0, 1, 0]) and np.allclose(A[:3, 2], [0, 0, 1])


def test_weighted_sampling_draws_in_proportion_to_the_largest_element():
    rng = np.random.default_rng(1)
    Y = np.stack([_random_cov(rng) * s for s in (1.0, 3.0, 0.2, 10.0)])
    expected = np.array([np.abs(y).max() for y in Y])
    expected /= expected.sum()
    np.testing.assert_allclose(sampling_weights(Y), expected, rtol=1e-12)
    draws = epoch_indices(np.random.default_rng(2), Y, 40_000)
    freq = np.bincount(draws, minlength=4) / len(draws)
    sigma = np.sqrt(expected * (1 - expected) / len(draws))
    assert np.all(np.abs(freq - expected) < 5 * sigma), (freq, expected)
    # Same seed, same draws (a resumed epoch sees the same samples).
    assert np.array_equal(draws, epoch_indices(np.random.default_rng(2), Y, 40_000))


def test_tempered_sampling_and_its_effective_sample_size_against_closed_forms():
    from scipy.stats import chisquare

    from neucov.learning.data import SamplingSpec
    from neucov.learning.trainset import effective_sample_size

    m = np.array([1e-6, 1e-4, 1e-2, 1.0])  # the maxima of four scans, as diagonal covariances
    Y = np.stack([np.eye(6) * v for v in m])
    gamma, mix = 0.5, 0.2
    tempered = (1 - mix) * m**gamma / np.sum(m**gamma) + mix / 4
    p = sampling_weights(Y, "tempered", gamma, mix)
    np.testing.assert_allclose(p, tempered, rtol=1e-12)
    np.testing.assert_allclose(sampling_weights(Y, "uniform"), 0.25)
    # Kish's ESS: 1 / sum p^2; the paper's law on these scans is about one scan.
    assert effective_sample_size(p) == pytest.approx(1 / np.sum(tempered**2), rel=1e-12)
    assert effective_sample_size(sampling_weights(Y)) < 1.03
    assert effective_sample_size(sampling_weights(Y, "uniform")) == pytest.approx(4.0)
    draws = epoch_indices(np.random.default_rng(3), Y, 20_000, SamplingSpec("tempered", gamma, mix))
    counts = np.bincount(draws, minlength=4)
    assert chisquare(counts, 20_000 * tempered).pvalue > 1e-3
    with pytest.raises(DataError, match="sampling mode"):
        sampling_weights(Y, "flat")


def test_voxel_reduce_keeps_one_point_per_occupied_voxel():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (5000, 3))
    refl = rng.uniform(0, 1, 5000)
    out, out_refl = voxel_reduce(pts, refl, 2.0)
    cells_in = {tuple(c) for c in np.floor(pts / 2.0).astype(int)}
    cells_out = [tuple(c) for c in np.floor(out / 2.0).astype(int)]
    assert len(cells_out) == len(set(cells_out)) == len(cells_in)
    # Every kept point is an input point with its own reflectance.
    index = {tuple(p): r for p, r in zip(pts, refl, strict=True)}
    assert all(index[tuple(p)] == r for p, r in zip(out, out_refl, strict=True))
    small, _ = fixed_size(out, out_refl, 64, np.random.default_rng(0))
    padded, _ = fixed_size(out[:10], out_refl[:10], 64, np.random.default_rng(0))
    assert small.shape == padded.shape == (64, 3)
    assert {tuple(p) for p in padded} == {tuple(p) for p in out[:10]}
    assert len({tuple(p) for p in small}) == 64


def test_table_without_split_column_is_a_clear_error(tmp_path):
    Y = _random_cov(np.random.default_rng(0))
    write_covariances(tmp_path / "cov", [("00", 1, "train", Y)], drop_split=True)
    with pytest.raises(DataError, match="no 'split' column") as err:
        load_targets(
            CovarianceStore({"covariances": str(tmp_path / "cov")}), "train", "h", "open3d"
        )
    assert str(tmp_path / "cov") in str(err.value)


def test_missing_scan_and_nonfinite_target_are_counted_skips(sim_copy, tmp_path):
    rng = np.random.default_rng(0)
    bad = _random_cov(rng)
    bad[0, 0] = np.nan
    spec = [("00", f, "train", _random_cov(rng)) for f in (3, 4, 5, 6)]
    spec += [("00", 7, "train", bad), ("00", 8, "val", _random_cov(rng))]
    write_covariances(tmp_path / "cov", spec)
    (sim_copy / "sequences" / "00" / "velodyne" / "000005.bin").unlink()
    data = load_training_data(
        CovarianceStore({"covariances": str(tmp_path / "cov")}),
        lambda seq: KittiOdometryReader(sim_copy, seq),
        ScanPreparer(0.5),
        "h",
        "open3d",
        splits=("train", "val"),
    )
    assert [t.frame for t in data["train"].targets] == [3, 4, 6]
    assert data.skipped["train"].missing_scan == [("00", 5)]
    assert data.skipped["train"].nonfinite_target == [("00", 7)]
    assert len(data["val"]) == 1 and data.skipped["val"].total == 0
    batch = data["train"].batch([0, 2], ScanPreparer(0.5))
    assert batch.Y.shape == (2, 6, 6) and batch.keys == [("00", 3), ("00", 6)]


def test_no_usable_training_rows_is_a_clear_error(sim_copy, tmp_path):
    bad = np.full((6, 6), np.inf)
    write_covariances(tmp_path / "cov", [("00", 3, "train", bad)])
    with pytest.raises(DataError, match="no usable training rows"):
        load_training_data(
            CovarianceStore({"covariances": str(tmp_path / "cov")}),
            lambda s: KittiOdometryReader(sim_copy, s),
            ScanPreparer(0.5),
            "h",
            "open3d",
        )


def test_fixed_size_of_empty_scan_is_a_clear_error():
    with pytest.raises(DataError, match="empty scan"):
        fixed_size(np.zeros((0, 3)), np.zeros(0), 8, np.random.default_rng(0))


def test_scan_store_stays_within_its_memory_budget_and_rereads_what_it_evicted(sim_root):
    from neucov.learning.trainset import ScanStore

    reader = KittiOdometryReader(sim_root, "00")
    one = reader.scan(0).points_velo.astype(np.float32).nbytes
    store = ScanStore(lambda s: reader, lambda p, r: (p, r), max_bytes=int(2.5 * one))
    first = store.get("00", 0)[0].copy()
    for f in range(1, 6):
        store.get("00", f)
        assert store.cached_bytes <= store.max_bytes
    assert store.reads == 6
    again = store.get("00", 0)[0]  # evicted: read again, the same points
    assert store.reads == 7 and np.array_equal(again, first)
    store.get("00", 0)
    assert store.reads == 7  # now cached
