"""The generate_covariances flow on real Prefect machinery: threads, a local Dask cluster of two
worker processes, and a real kill of a running job followed by a resume."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from neucov import tables
from neucov.flows.spec import RunSpec
from neucov.generation import job as generate
from neucov.sql import connect

pytestmark = pytest.mark.slow

OVERRIDES = {
    "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
    "perturbation": {"n_trials": 6},
    "icp": {"max_iterations": 20},
    "split": {"n_train": 6, "n_val": 2, "n_test": 2},
    "generation": {"shard_size": 3, "retries": 0},
}


def _rows(catalog):
    con = connect({n: catalog.path(n) for n in generate.TABLES})
    return con.sql("SELECT frame, cov FROM covariances ORDER BY frame").fetchall()


def _in_process_rows(catalog_for, sim_root, catalog, overrides=OVERRIDES):
    """The rows of the same config run in this process, shard by shard, in a fresh data root:
    the reference the flow runs must equal bit for bit."""
    ref = catalog_for(sim_root, catalog.file.parent / "ref")
    cfg = ref.config("test", overrides)
    reader = ref.open_sequence("sim", "00")
    shards, _ = generate.plan({"00": reader}, cfg, ["00"], {"00": (5, 14)})
    for s in shards:
        generate.process_shard(reader, s, cfg, {n: ref.path(n) for n in generate.TABLES})
    return _rows(ref)


def _flow_run(catalog, runner, **extra):
    from neucov.flows.generate import generate_covariances

    overrides = {
        **OVERRIDES,
        "generation": {**OVERRIDES["generation"], "task_runner": runner, "max_workers": 2, **extra},
    }
    spec = RunSpec(catalog_file=str(catalog.file), profile="test", overrides=overrides)
    return generate_covariances(spec=spec, sequences=["00"], frame_ranges={"00": (5, 14)})


def test_flow_with_threads_writes_the_selected_frames(prefect_harness, sim_root, catalog_for):
    catalog = catalog_for(sim_root)
    summary = _flow_run(catalog, "threads")
    assert summary["done"] == 10 and summary["failed"] == 0 and summary["shards_failed"] == 0
    assert "| 10 | 0 | 0 | 0 |" in summary["markdown"]
    rows = _rows(catalog)
    assert len(rows) == 10 and len({r[0] for r in rows}) == 10
    # Re-running the deployment-style flow is a no-op for finished frames.
    again = _flow_run(catalog, "threads")
    assert again["done"] == 0 and again["skipped"] == 10
    assert len(_rows(catalog)) == 10


def test_flow_on_a_local_dask_cluster_of_two_worker_processes(
    prefect_harness, sim_root, catalog_for, monkeypatch
):
    pytest.importorskip("prefect_dask")
    from distributed import LocalCluster

    # Dask workers are separate processes: they must talk to the same Prefect server.
    monkeypatch.setenv("PREFECT_API_URL", prefect_harness)
    catalog = catalog_for(sim_root)
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        summary = _flow_run(catalog, "dask", dask_address=cluster.scheduler_address)
        assert len(cluster.workers) == 2
    assert summary["done"] == 10 and summary["shards_failed"] == 0
    # Same config, same seed: the Dask run equals a plain in-process run bit for bit.
    got, want = _rows(catalog), _in_process_rows(catalog_for, sim_root, catalog)
    assert [r[0] for r in got] == [r[0] for r in want]
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(got, want, strict=True))


def _n_rows(root) -> int:
    try:
        return tables.read(root, "covariances", ["frame"]).num_rows
    except Exception:  # the table is being created
        return 0


def _cli(catalog):
    args = [
        sys.executable,
        "-m",
        "neucov.flows.cli",
        "--catalog",
        str(catalog.file),
        "generate",
        "--sequence",
        "00",
        "--frames",
        "5:14",
        "--profile",
        "test",
    ]
    for section, values in OVERRIDES.items():
        for key, value in values.items():
            args += ["--set", f"{section}.{key}={value}"]
    args += ["--set", "generation.task_runner=sequential", "--set", "generation.shard_size=2"]
    return args


def test_killed_job_resumes_without_duplicates_or_gaps(prefect_harness, sim_root, catalog_for):
    catalog = catalog_for(sim_root)
    env = {**os.environ, "PREFECT_API_URL": prefect_harness}
    cov_root = catalog.path("covariances")
    proc = subprocess.Popen(
        _cli(catalog),
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 240
        while time.time() < deadline and _n_rows(cov_root) < 4:
            assert proc.poll() is None, "the job ended before it could be killed"
            time.sleep(0.2)
        assert _n_rows(cov_root) >= 4, "no shard finished in time"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # a real kill, not a flag
        proc.wait()
    partial = len(_rows(catalog))
    assert 0 < partial < 10
    done = subprocess.run(_cli(catalog), env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = _rows(catalog)
    frames = [r[0] for r in rows]
    assert len(frames) == 10 and len(set(frames)) == 10  # no duplicates, no gaps
    # The same covariances as an uninterrupted run of the same config.
    want = _in_process_rows(
        catalog_for, sim_root, catalog, {**OVERRIDES, "generation": {"shard_size": 2}}
    )
    assert frames == [r[0] for r in want]
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(rows, want, strict=True))
