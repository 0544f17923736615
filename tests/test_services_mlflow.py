"""MLflow over HTTP: a real `mlflow server` (SQLite backend, artifact folder) on 127.0.0.1, a
short training against it, and the run, its metrics and the registered model found again through
MLflow's client."""

import os
import sys

import pytest
from service_utils import free_port, start_group, stop_tree, tail, wait_json

from neucov.generation import job as generate

pytestmark = [pytest.mark.services, pytest.mark.slow]

DATA = {
    "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
    "perturbation": {"n_trials": 6},
    "split": {"n_train": 8, "n_val": 3, "n_test": 3},
    "generation": {"shard_size": 20, "task_runner": "sequential"},
    "train": {"epochs": 2, "batch_size": 4, "num_threads": 1, "n_plot_scans": 1},
}


@pytest.fixture
def mlflow_server(tmp_path):
    port = free_port()
    log = tmp_path / "mlflow.log"
    args = [
        sys.executable,
        "-m",
        "mlflow",
        "server",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--backend-store-uri",
        f"sqlite:///{tmp_path / 'mlflow.db'}",
        "--artifacts-destination",
        str(tmp_path / "artifacts"),
        "--workers",
        "1",
        "--allowed-hosts",
        f"127.0.0.1:{port},localhost:{port}",
    ]
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    proc = start_group(args, env, tmp_path, log)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_json(f"{url}/api/2.0/mlflow/experiments/search?max_results=1", 120, proc, log)
        yield url, log
    finally:
        left = stop_tree(proc)
        assert not left, f"mlflow server left processes {left}\n{tail(log)}"


def test_training_against_a_real_mlflow_server(mlflow_server, sim_root, catalog_for, monkeypatch):
    import mlflow

    from neucov.flows.tracking import track_training as train_covariance_model

    url, log = mlflow_server
    monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
    catalog = catalog_for(sim_root)
    assert catalog.tracking_uri == url
    cfg = catalog.config("test", DATA)
    reader = catalog.open_sequence("sim", "00")
    shards, _ = generate.plan_generation(
        {"00": generate.candidate_frames(reader, (5, 25), 4, 2, "partial")}, cfg
    )
    for shard in shards:
        generate.process_shard(reader, shard, cfg, {n: catalog.path(n) for n in generate.TABLES})

    run = train_covariance_model(catalog, cfg)

    client = mlflow.MlflowClient(tracking_uri=url)
    experiment = client.get_experiment_by_name("neucov-covariance")
    assert experiment is not None, tail(log)
    found = client.get_run(run.run_id)
    assert found.info.status == "FINISHED"
    assert found.data.tags["neucov.data_hash"] == cfg.result_hash()
    assert found.data.params["perturbation.n_trials"] == "6"
    # Artifacts go through the server's artifact store, not a local folder of the client.
    assert found.info.artifact_uri.startswith("mlflow-artifacts:"), found.info.artifact_uri
    history = client.get_metric_history(run.run_id, "val_kl")
    assert len(history) == 2 and all(h.value == h.value for h in history)  # 2 epochs, no NaN
    assert {"train_loss", "val_kl", "val_mae_x", "val_mae_yaw"} <= set(found.data.metrics)
    # The model is registered, versioned and marked champion; it loads back over HTTP.
    name = catalog.entry("covariance_model").get("names")["scan"]
    champion = client.get_model_version_by_alias(name, "champion")
    assert champion.run_id == run.run_id
    artifacts = {a.path for a in client.list_artifacts(run.run_id)}
    assert artifacts, "no artifacts reached the server's artifact store"
    model = mlflow.pyfunc.load_model(f"models:/{name}@champion")
    assert model is not None and model.metadata.run_id == run.run_id
