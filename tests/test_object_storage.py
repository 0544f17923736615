"""Tables on object storage: a real S3-compatible server (moto's server mode, its own process on
loopback), overlapping writers and kills at random moments there, then the flows (Dask workers
included), SQL, training and the Kalman evaluation reading and writing the tables through it."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import gen_worker  # noqa: E402
from test_object_store import failure_row  # noqa: E402
from test_tables_reliability import WORKER, _assert_same, _covs, _kill_loop, _trial_keys  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.services]

BUCKET = "neucov-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """A moto S3 server on a free loopback port; the AWS_* variables point at it."""
    pytest.importorskip("moto")
    import boto3

    port = _free_port()
    server = subprocess.Popen(
        # The module, not the moto_server script: a virtual environment may lack the script.
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    endpoint = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            urllib.request.urlopen(f"{endpoint}/moto-api/", timeout=1)
            break
        except OSError:
            time.sleep(0.1)
    env = {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": endpoint,
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    boto3.client("s3").create_bucket(Bucket=BUCKET)
    try:
        yield f"s3://{BUCKET}"
    finally:
        server.terminate()
        server.wait(timeout=30)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="module")
def local_reference(sim_root, tmp_path_factory):
    root = tmp_path_factory.mktemp("local-reference")
    gen_worker.main(str(sim_root), str(root), "0:29", 6)
    return _covs(root)


def test_the_server_honours_conditional_writes_and_the_probe_leaves_nothing(s3):
    """moto >= 5.0.15 answers a second If-None-Match PUT with 412 (5.0.0 overwrote the object,
    and concurrent commits then replaced each other: 3 of 9 rows left after eight at once)."""
    import boto3

    from neucov import object_store

    object_store._checked.clear()
    object_store.require_atomic_commits(f"{s3}/probe-check/trials")
    listed = boto3.client("s3").list_objects_v2(Bucket=BUCKET, Prefix="probe-check/")
    assert listed.get("KeyCount", 0) == 0


def test_eight_writers_committing_at_once_keep_every_row(s3):
    """The race the probe guards against, through neucov's write path: eight threads merge a row
    each at the same moment; every commit survives (against moto 5.0.0, deltalake alone kept 3 of
    9 appends)."""
    import threading

    from neucov import tables

    root = f"{s3}/race/failures"
    start = threading.Barrier(8)
    errors = []

    def one(frame: int) -> None:
        table = failure_row(frame)
        start.wait()
        try:
            tables.write(root, "failures", table)
        except Exception as exc:  # noqa: BLE001 (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(f,)) for f in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    frames = sorted(tables.read(root, "failures", columns=["frame"])["frame"].to_pylist())
    assert frames == list(range(8))


def test_overlapping_writers_and_kills_on_s3_lose_and_duplicate_nothing(
    s3, sim_root, local_reference
):
    root = f"{s3}/kills"
    procs = [
        subprocess.Popen([sys.executable, WORKER, str(sim_root), root, fr, str(n)])
        for fr, n in [("0:17", 4), ("9:29", 3)]
    ]
    assert [p.wait(timeout=600) for p in procs] == [0, 0]
    got = _covs(root)
    _assert_same(got, {f: local_reference[f] for f in got})
    _kill_loop(sim_root, root, n_kills=10, seed=7)
    _assert_same(_covs(root), local_reference)
    keys = _trial_keys(root)
    assert len(keys) == len(set(keys)) == 8 * len(local_reference)


def test_flows_sql_training_and_evaluation_on_s3(
    s3, prefect_harness, sim_root, catalog_for, tmp_path, monkeypatch
):
    pytest.importorskip("prefect_dask")
    from distributed import LocalCluster
    from typer.testing import CliRunner

    from neucov import tables
    from neucov.flows.cli import app
    from neucov.flows.evaluate import evaluate_kalman
    from neucov.flows.generate import generate_covariances
    from neucov.flows.spec import RunSpec
    from neucov.flows.tracking import track_training as train_covariance_model

    tables_root = f"{s3}/pipeline"
    monkeypatch.setenv("NEUCOV_TABLES_ROOT", tables_root)
    monkeypatch.setenv("PREFECT_API_URL", prefect_harness)
    catalog = catalog_for(sim_root, tmp_path / "data")
    assert catalog.table_uri("covariances") == f"{tables_root}/covariances"
    overrides = {
        "split": {"n_train": 8, "n_val": 3, "n_test": 4},
        "generation": {"task_runner": "dask", "shard_size": 4, "retries": 0},
        "perturbation": {"n_trials": 6},
    }
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        gen = {**overrides["generation"], "dask_address": cluster.scheduler_address}
        summary = generate_covariances(
            spec=RunSpec(
                catalog_file=str(catalog.file),
                profile="test",
                overrides={**overrides, "generation": gen},
            )
        )
    assert summary["done"] == 15 and summary["shards_failed"] == 0
    assert tables.version(f"{tables_root}/covariances") is not None
    assert not (tmp_path / "data" / "tables").exists()  # nothing went to the local disk

    result = CliRunner().invoke(
        app,
        ["--catalog", str(catalog.file), "sql", "-f", "json",
         "SELECT split, count(*) AS n FROM covariances GROUP BY split ORDER BY split"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert __import__("json").loads(result.stdout) == [
        {"split": "test", "n": 4}, {"split": "train", "n": 8}, {"split": "val", "n": 3}
    ]  # fmt: skip

    cfg = catalog.config("test", {**overrides, "train": {"epochs": 1, "num_threads": 1}})
    run = train_covariance_model(catalog, cfg, register=False)
    assert np.isfinite(run.trained.best_val_kl)

    from test_evaluation import TablePredictor

    rows = evaluate_kalman(
        spec=RunSpec(catalog_file=str(catalog.file), profile="test", overrides=overrides),
        sequences=["00"],
        frame_ranges={"00": (6, 20)},
        strategies=["fixed", "oracle_own_map"],
        predictor=TablePredictor(
            catalog.table_uri("covariances"), cfg.result_hash(), cfg.icp.engine
        ),
    )
    assert {r["strategy"] for r in rows} >= {"icp_only", "oracle_own_map"}
    stored = tables.read(f"{tables_root}/kf_results", "kf_results")
    assert stored.num_rows == len(rows) and set(stored["sequence"].to_pylist()) == {"00"}
