"""Covariance generation, library side: shards over a simulated sequence, resume, bad scans."""

import numpy as np
import pytest

from neucov import tables
from neucov.config import build_config, deep_update
from neucov.datasets import KittiOdometryReader
from neucov.generation import job as generate
from neucov.sql import connect

TEST_CFG = {
    "local_map": {
        "n_prev": 4,
        "n_next": 2,
        "map_voxel_m": 1.0,
        "scan_voxel_m": 0.5,
        "edge_policy": "partial",
    },
    "perturbation": {"n_trials": 6},
    "icp": {"max_iterations": 20},
    "split": {"n_train": 6, "n_val": 2, "n_test": 2},
    "generation": {"shard_size": 4, "task_runner": "sequential"},
}


def _run(reader, cfg, roots, frame_range=None):
    cands = {
        reader.sequence: generate.candidate_frames(
            reader,
            frame_range,
            cfg.local_map.n_prev,
            cfg.local_map.n_next,
            cfg.local_map.edge_policy,
        )
    }
    shards, counts = generate.plan_generation(cands, cfg)
    reports = [generate.process_shard(reader, s, cfg, roots) for s in shards]
    return shards, counts, reports


def _roots(base):
    return {name: base / name for name in generate.TABLES}


def _covs(root):
    con = connect({"covariances": root})
    return {
        f: np.array(c).reshape(6, 6)
        for f, c in con.sql("SELECT frame, cov FROM covariances ORDER BY frame").fetchall()
    }


@pytest.mark.slow
def test_shards_write_valid_reproducible_covariances_and_resume(sim_root, tmp_path):
    cfg = build_config(TEST_CFG)
    reader = KittiOdometryReader(sim_root, "00")
    roots = _roots(tmp_path / "a")
    shards, counts, reports = _run(reader, cfg, roots, (5, 24))
    assert counts == {"train": 6, "val": 2, "test": 2}
    selected = sorted(f for s in shards for f in s.frames)
    assert len(selected) == 10 and all(5 <= f <= 24 for f in selected)
    assert sum(r.done for r in reports) == 10 and sum(r.failed for r in reports) == 0

    con = connect(roots)
    rows = con.sql(
        "SELECT frame, split, cov, cov_centered, mean, n_trials, n_map_scans, "
        "config_hash, engine FROM covariances ORDER BY frame"
    ).fetchall()
    assert [r[0] for r in rows] == selected
    assert sorted(r[1] for r in rows) == sorted(["train"] * 6 + ["val"] * 2 + ["test"] * 2)
    trials = con.sql("SELECT frame, xi_err FROM trials ORDER BY frame, trial").fetchall()
    assert len(trials) == 10 * 6
    for frame, _split, cov, cov_c, mean, n, n_scans, h, engine in rows:
        Y = np.array(cov).reshape(6, 6)
        xi = np.array([t[1] for t in trials if t[0] == frame])
        # The paper's Y is uncentred: 1/(n-1) sum xi xi^T; the centred one is np.cov.
        np.testing.assert_allclose(Y, xi.T @ xi / (n - 1), rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(np.array(cov_c).reshape(6, 6), np.cov(xi.T), atol=1e-15)
        np.testing.assert_allclose(mean, xi.mean(axis=0), atol=1e-15)
        assert np.allclose(Y, Y.T) and np.linalg.eigvalsh(Y).min() >= -1e-15
        assert n == 6 and 1 <= n_scans <= 6 and h == cfg.result_hash() and engine == "open3d"
    commit = tables.history(roots["covariances"])[0]
    assert commit["config_hash"] == cfg.result_hash() and commit["engine_backend"] == "open3d"
    assert commit["open3d"].startswith("0.") and commit["neucov"]
    [(config_json,)] = con.sql(
        f"SELECT config FROM configs WHERE config_hash = '{cfg.result_hash()}'"
    ).fetchall()
    assert build_config(__import__("json").loads(config_json)) == cfg

    # Re-running the same config skips every finished frame and commits nothing new.
    version_before = tables.version(roots["covariances"])
    again = [generate.process_shard(reader, s, cfg, roots) for s in shards]
    assert sum(r.skipped for r in again) == 10 and sum(r.done for r in again) == 0
    assert tables.version(roots["covariances"]) == version_before

    # Bit for bit from the same seed, in a fresh table.
    roots_b = _roots(tmp_path / "b")
    _run(reader, cfg, roots_b, (5, 24))
    a, b = _covs(roots["covariances"]), _covs(roots_b["covariances"])
    assert a.keys() == b.keys() and all(np.array_equal(a[f], b[f]) for f in a)


@pytest.mark.slow
def test_corrupt_scan_gives_one_failure_row_and_the_rest_is_written(sim_copy, tmp_path):
    cfg = build_config({**TEST_CFG, "split": {"n_train": 100, "n_val": 0, "n_test": 0}})
    bad = sim_copy / "sequences" / "00" / "velodyne" / "000012.bin"
    bad.write_bytes(bad.read_bytes()[:-7])  # no longer a multiple of 16 bytes
    reader = KittiOdometryReader(sim_copy, "00")
    roots = _roots(tmp_path)
    _, _, reports = _run(reader, cfg, roots, (8, 16))
    con = connect(roots)
    failures = con.sql("SELECT frame, stage, error, message FROM failures").fetchall()
    assert len(failures) == 1
    frame, stage, error, message = failures[0]
    assert (frame, stage, error) == (12, "load", "DataError")
    assert "000012.bin" in message and "frame 12" in message and "16" in message
    done = [r[0] for r in con.sql("SELECT frame FROM covariances ORDER BY frame").fetchall()]
    assert done == [f for f in range(8, 17) if f != 12]
    # Neighbours of the bad scan build their maps from the scans that remain.
    n_scans = dict(con.sql("SELECT frame, n_map_scans FROM covariances").fetchall())
    assert n_scans[11] == 5 and n_scans[8] == 6
    # The failure counts as finished: a re-run does not write a second failures row.
    [
        generate.process_shard(reader, s, cfg, roots)
        for s in generate.plan_generation({"00": list(range(8, 17))}, cfg)[0]
    ]
    con = connect(roots)  # held: DuckDB 1.4 closes a connection nothing references
    assert con.sql("SELECT count(*) FROM failures").fetchall() == [(1,)]
    assert tables.read(roots["covariances"], "covariances").num_rows == 8


def test_dry_run_counts_what_is_done_and_times_the_rest_from_measured_rows(sim_root, tmp_path):
    cfg = build_config(TEST_CFG)
    reader = KittiOdometryReader(sim_root, "00")
    roots = _roots(tmp_path)
    shards, _ = generate.plan({"00": reader}, cfg, ["00"], {"00": (5, 14)})
    before = generate.dry_run(shards, cfg, roots)
    assert (before.todo, before.done) == (10, {"00": 0}) and "estimate" in before.rate_source
    # Without rows the estimate counts a map per map draw.
    draws = build_config(
        deep_update(TEST_CFG, {"local_map": {"pose_noise_m": 0.01, "map_draws": 3}})
    )
    assert generate.dry_run(shards, draws, roots).seconds_per_scan == pytest.approx(
        before.seconds_per_scan + 2 * 5.0
    )
    generate.process_shard(reader, shards[0], cfg, roots)
    after = generate.dry_run(shards, cfg, roots)
    assert after.done == {"00": len(shards[0].frames)} and after.todo == 10 - after.done["00"]
    assert "this configuration" in after.rate_source
    rows = tables.read(roots["covariances"], "covariances").to_pylist()
    assert {r["engine_backend"] for r in rows} == {"open3d"}
    measured = sorted(r["frame_seconds"] for r in rows)
    assert after.seconds_per_scan == pytest.approx(float(np.median(measured)))
    assert all(r["frame_seconds"] >= r["seconds"] > 0 for r in rows)
    assert after.eta_s == pytest.approx(after.todo * after.seconds_per_scan)
