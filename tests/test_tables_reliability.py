"""Nothing lost, nothing duplicated: re-runs over other ranges and shard sizes, overlapping and
concurrent writers, kills at random moments, failures retried, damaged files, readers outside
neucov. Every scenario ends compared with one uninterrupted run, frame by frame, bit for bit."""

import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import duckdb
import numpy as np
import pytest

from neucov import tables
from neucov.datasets import KittiOdometryReader
from neucov.errors import ConfigError, DataError
from neucov.generation import job as generate
from neucov.sql import connect, connection_errors

sys.path.insert(0, str(Path(__file__).parent))
import gen_worker  # noqa: E402

pytestmark = pytest.mark.slow
WORKER = str(Path(__file__).parent / "gen_worker.py")


def _covs(tables_root) -> dict[int, tuple[str, np.ndarray]]:
    con = connect(gen_worker.roots(str(tables_root)))
    rows = con.sql("SELECT frame, split, cov FROM covariances ORDER BY frame").fetchall()
    frames = [r[0] for r in rows]
    assert len(frames) == len(set(frames)), f"duplicate frames: {sorted(frames)}"
    return {f: (s, np.array(c)) for f, s, c in rows}


def _trial_keys(tables_root) -> list[tuple[int, int]]:
    con = connect(gen_worker.roots(str(tables_root)))
    return con.sql("SELECT frame, trial FROM trials ORDER BY frame, trial").fetchall()


def _assert_same(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for f in want:
        assert got[f][0] == want[f][0], f"frame {f}: split {got[f][0]} != {want[f][0]}"
        assert np.array_equal(got[f][1], want[f][1]), f"frame {f}: covariance differs"


@pytest.fixture(scope="module")
def reference(sim_root, tmp_path_factory):
    """One uninterrupted run over every frame, in shards of 6."""
    root = tmp_path_factory.mktemp("reference")
    gen_worker.main(str(sim_root), str(root), "0:29", 6)
    return _covs(root)


def _run(sim_root, root, frames, shard_size):
    gen_worker.main(str(sim_root), str(root), frames, shard_size)


def test_partial_rerun_keeps_every_row_and_adds_the_new_one(sim_root, tmp_path, reference):
    """The reported data loss: a full run, then one over frames 25:29, used to leave 19 rows."""
    cfg = gen_worker.config(6)
    reader = KittiOdometryReader(sim_root, "00")
    shards, counts = generate.plan({"00": reader}, cfg)
    for shard in shards:
        generate.process_shard(reader, shard, cfg, gen_worker.roots(str(tmp_path)))
    first = _covs(tmp_path)
    assert len(first) == sum(counts.values()) == 22
    _run(sim_root, tmp_path, "25:29", 6)
    after = _covs(tmp_path)
    new = sorted(set(after) - set(first))
    assert set(first) <= set(after) and len(new) == 1 and 25 <= new[0] <= 29
    assert after[new[0]][0] == generate.UNASSIGNED
    for f in first:  # the old rows are untouched
        assert np.array_equal(after[f][1], first[f][1]) and after[f][0] == first[f][0]
    _assert_same(after, {f: reference[f] for f in after})


def test_runs_over_other_ranges_and_shard_sizes_add_up_to_one_run(sim_root, tmp_path, reference):
    for frames, shard_size in [("10:19", 4), ("0:14", 3), ("12:29", 5), ("0:29", 7), ("3:8", 1)]:
        _run(sim_root, tmp_path, frames, shard_size)
    _assert_same(_covs(tmp_path), reference)
    keys = _trial_keys(tmp_path)
    assert len(keys) == len(set(keys)) == 8 * len(reference)


def test_overlapping_writers_started_together_write_each_frame_once(sim_root, tmp_path, reference):
    jobs = [("0:20", 3), ("8:29", 4), ("5:25", 6), ("0:29", 5)]
    procs = [
        subprocess.Popen([sys.executable, WORKER, str(sim_root), str(tmp_path), fr, str(n)])
        for fr, n in jobs
    ]
    assert [p.wait(timeout=600) for p in procs] == [0] * len(jobs)
    _assert_same(_covs(tmp_path), reference)
    keys = _trial_keys(tmp_path)
    assert len(keys) == len(set(keys)) == 8 * len(reference)


def _kill_loop(sim_root, root, n_kills: int, seed: int, env=None) -> list[float]:
    rng = random.Random(seed)
    moments = []
    for _ in range(n_kills):
        proc = subprocess.Popen(
            [sys.executable, WORKER, str(sim_root), str(root), "0:29", "5"],
            env=env,
            start_new_session=True,
        )
        moment = rng.uniform(1.5, 6.0)
        try:
            proc.wait(timeout=moment)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        moments.append(moment)
    # The re-run. Under heavy load a worker has, rarely, died of SIGABRT on its own (3 of about
    # 120 runs here; cause not found, see docs/tables.md): one more re-run is what a user would do,
    # and the tables must be whole after it.
    for _attempt in range(2):
        final = subprocess.run(
            [sys.executable, WORKER, str(sim_root), str(root), "0:29", "5"],
            env=env,
            timeout=600,
            capture_output=True,
            text=True,
        )
        if final.returncode == 0:
            break
        print(f"re-run ended with {final.returncode}:\n{final.stderr[-3000:]}")
    assert final.returncode == 0, final.stderr[-3000:]
    return moments


def _descendants_alive(pid_marker: str) -> list[str]:
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if pid_marker in line and "ps -eo" not in line]


def test_kill_at_random_moments_then_rerun_has_no_duplicates_no_gaps(sim_root, tmp_path, reference):
    _kill_loop(sim_root, tmp_path, n_kills=10, seed=1)
    _assert_same(_covs(tmp_path), reference)
    keys = _trial_keys(tmp_path)
    assert len(keys) == len(set(keys)) == 8 * len(reference)
    assert not _descendants_alive(str(tmp_path))
    # What the killed writers left (data files never committed) is removed at the next start;
    # these tables are insert-only, so every file left is one the current version reads.
    for name in ("trials", "covariances"):
        root = tmp_path / name
        tables.vacuum(root, retention_hours=0)
        on_disk = {str(p) for p in root.glob("sequence=*/*.parquet")}
        assert on_disk == set(tables.open_table(root).file_uris())
    _assert_same(_covs(tmp_path), reference)


def test_a_fixed_input_is_retried_and_its_failure_resolved(sim_copy, tmp_path):
    bad = sim_copy / "sequences" / "00" / "velodyne" / "000012.bin"
    good = bad.read_bytes()
    bad.write_bytes(good[:-7])
    _run(sim_copy, tmp_path, "10:14", 5)
    con = connect(gen_worker.roots(str(tmp_path)))
    assert con.sql("SELECT frame, attempts FROM failures").fetchall() == [(12, 1)]
    # The same bad input: skipped, not retried, on a plain re-run.
    _run(sim_copy, tmp_path, "10:14", 5)
    assert con.sql("SELECT count(*) FROM covariances").fetchall() == [(4,)]
    # --retry-failed retries it even with the input unchanged: it fails again, counted.
    cfg = gen_worker.config(5)
    reader = KittiOdometryReader(sim_copy, "00")
    (shard,) = generate.plan({"00": reader}, cfg, ["00"], {"00": (10, 14)})[0]
    report = generate.process_shard(
        reader, shard, cfg, gen_worker.roots(str(tmp_path)), retry_failed=True
    )
    assert report.failed == 1
    con = connect(gen_worker.roots(str(tmp_path)))
    assert con.sql("SELECT frame, attempts FROM failures").fetchall() == [(12, 2)]
    # Fixed: the inputs changed, so a plain re-run retries it; the failure is resolved.
    bad.write_bytes(good)
    _run(sim_copy, tmp_path, "10:14", 5)
    con = connect(gen_worker.roots(str(tmp_path)))
    assert con.sql("SELECT frame FROM covariances ORDER BY frame").fetchall() == [
        (f,) for f in range(10, 15)
    ]
    [(created, resolved)] = con.sql(
        "SELECT created_at, resolved_at FROM failures WHERE frame = 12"
    ).fetchall()
    assert resolved > created  # null until the frame succeeded


def test_changed_inputs_make_rows_stale(sim_copy, tmp_path):
    _run(sim_copy, tmp_path, "10:12", 3)
    reader = KittiOdometryReader(sim_copy, "00")
    roots = gen_worker.roots(str(tmp_path))
    assert generate.stale_rows({"00": reader}, roots) == []
    scan = sim_copy / "sequences" / "00" / "velodyne" / "000013.bin"
    data = bytearray(scan.read_bytes())
    data[:16] = np.array([1.0, 2.0, 3.0, 0.5], np.float32).tobytes()
    scan.write_bytes(bytes(data))
    # Frame 13 is in the local maps (4 previous, 2 next scans) of 11 and 12, not of 10.
    stale = generate.stale_rows({"00": KittiOdometryReader(sim_copy, "00")}, roots)
    assert sorted(r["frame"] for r in stale) == [11, 12]


def test_an_empty_neighbour_scan_does_not_count_in_the_map(sim_copy, tmp_path):
    (sim_copy / "sequences" / "00" / "velodyne" / "000011.bin").write_bytes(b"")
    _run(sim_copy, tmp_path, "12:12", 1)
    con = connect(gen_worker.roots(str(tmp_path)))
    [(n_scans, partial)] = con.sql("SELECT n_map_scans, partial_map FROM covariances").fetchall()
    assert n_scans == 5 and partial


def test_a_damaged_data_file_is_named_and_other_tables_still_query(sim_root, tmp_path):
    _run(sim_root, tmp_path, "10:12", 3)
    files = sorted((tmp_path / "covariances").glob("sequence=00/*.parquet"))
    files[0].write_bytes(files[0].read_bytes()[:100])
    con = connect(gen_worker.roots(str(tmp_path)))
    assert con.sql("SELECT count(*) FROM trials").fetchall() == [(24,)]
    with pytest.raises(DataError, match=files[0].name):
        tables.read(tmp_path / "covariances", "covariances")
    bad_log = tmp_path / "failures" / "_delta_log"
    bad_log.mkdir(parents=True)
    (bad_log / "00000000000000000000.json").write_text("{not json")
    con = connect(gen_worker.roots(str(tmp_path)))
    assert "failures" in connection_errors(con)
    # Reading the damaged table fails, naming it; it never reads as empty.
    with pytest.raises(duckdb.Error, match="table failures cannot be read: .*Json"):
        con.sql("SELECT count(*) FROM failures").fetchall()
    assert con.sql("SELECT count(*) FROM trials").fetchall() == [(24,)]


def test_readers_outside_neucov_get_sequence_as_a_string(sim_root, tmp_path):
    _run(sim_root, tmp_path, "10:11", 2)
    root = str(tmp_path / "covariances")
    # The one-liners docs/tables.md gives.
    import duckdb
    import polars as pl
    from deltalake import DeltaTable

    pdf = DeltaTable(root).to_pandas()
    assert pdf["sequence"].tolist() == ["00", "00"]
    assert pl.read_delta(root)["sequence"].to_list() == ["00", "00"]
    rel = duckdb.from_arrow(DeltaTable(root).to_pyarrow_dataset())
    assert rel.select("sequence").fetchall() == [("00",), ("00",)]


def test_old_versions_stay_readable(sim_root, tmp_path):
    _run(sim_root, tmp_path, "10:11", 2)
    root = tmp_path / "covariances"
    v = tables.version(root)
    _run(sim_root, tmp_path, "12:15", 2)
    assert tables.read(root, "covariances").num_rows == 6
    assert tables.read(root, "covariances", version=v).num_rows == 2
    con = connect(gen_worker.roots(str(tmp_path)), versions={"covariances": v})
    assert con.sql("SELECT count(*) FROM covariances").fetchall() == [(2,)]


def test_absurd_trial_counts_are_refused_with_an_estimate(sim_root):
    cfg = gen_worker.config(6).model_copy(
        update={
            "perturbation": gen_worker.config(6).perturbation.model_copy(
                update={"n_trials": 1_000_000}
            )
        }
    )
    reader = KittiOdometryReader(sim_root, "00")
    with pytest.raises(ConfigError, match=r"n_trials=1000000.*core-hours.*GiB"):
        generate.plan({"00": reader}, cfg)


def test_a_read_only_folder_fails_before_any_work(tmp_path):
    if os.geteuid() == 0:
        # root writes anywhere; a folder that is a file stands in for an unwritable one
        blocker = tmp_path / "tables"
        blocker.write_text("not a folder")
        with pytest.raises(tables.TableWriteError, match="not writable"):
            tables.check_writable(blocker / "covariances")
        return
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    with pytest.raises(tables.TableWriteError, match="not writable"):
        tables.check_writable(folder / "covariances")


def test_plain_parquet_tables_of_earlier_releases_are_converted_keeping_their_files(tmp_path):
    import datetime as dt

    import pyarrow.parquet as pq

    root = tmp_path / "covariances"
    (root / "sequence=00").mkdir(parents=True)
    row = {f.name: None for f in tables.SCHEMAS["covariances"]}
    row.update(frame=3, split="train", cov=np.eye(6), mean=np.zeros(6), cov_centered=np.eye(6),
               cov_hessian=np.eye(6), cov_censi=np.eye(6), engine="fast", config_hash="h",
               created_at=dt.datetime.now(dt.UTC))  # fmt: skip
    old = tables.to_table("covariances", [row]).drop_columns(["inputs_hash"])
    pq.write_table(old, root / "sequence=00" / "shard-000003-000003-h-fast.parquet")
    assert tables.read(root, "covariances")["sequence"].to_pylist() == ["00"]
    assert (root / "_legacy_parquet" / "sequence=00").is_dir()
    assert generate.frame_status(
        {"covariances": root, "failures": tmp_path / "failures"}, "00", "h", "fast"
    ).done == {3: None}
