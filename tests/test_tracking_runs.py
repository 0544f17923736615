"""What the Table 2 and Kalman runs record: their configuration, the covariances table they read
(as the run's MLflow dataset input, with its Delta version and config hash), and their files in
folders (plots/, tables/), never flat at the run's root."""

from __future__ import annotations

import mlflow
import pyarrow as pa
import pytest

from neucov.flows import tracking


@pytest.fixture
def catalog(tmp_path, monkeypatch):
    """A catalog on a SQLite store with a covariances table at Delta version 1."""
    from deltalake import write_deltalake

    from neucov.flows.catalog import Catalog

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    catalog = Catalog.load(None, tmp_path / "data")
    root = catalog.table_uri("covariances")
    rows = pa.table({"sequence": ["00"], "frame": [1], "config_hash": ["x"]})
    write_deltalake(root, rows)
    write_deltalake(root, rows, mode="append")
    yield catalog
    mlflow.set_tracking_uri(None)


def _inputs(run_id: str):
    run = mlflow.MlflowClient().get_run(run_id)
    return run, [d for d in run.inputs.dataset_inputs]


def test_a_kalman_run_logs_its_input_and_keeps_110_plots_in_a_folder(catalog, tmp_path):
    cfg = catalog.config("test")
    files = []
    for seed in (0, 1):  # per-seed plots of the same names come from two folders
        folder = tmp_path / "reports" / f"seed{seed}"
        folder.mkdir(parents=True)
        for i in range(55):
            (folder / f"frame{i:03d}.png").write_bytes(b"\x89PNG\r\n\x1a\n")
            files.append(folder / f"frame{i:03d}.png")
    (tmp_path / "reports" / "table3.md").write_text("| strategy | ADE |\n")
    files.append(tmp_path / "reports" / "table3.md")
    rows = [{"sequence": "00", "strategy": "fixed", "ade_m": 0.02, "fde_m": 0.03}]
    run_id = tracking.log_evaluation_run(catalog, {"profile": "test"}, rows, files, "k", cfg=cfg)
    client = mlflow.MlflowClient()
    root = client.list_artifacts(run_id)
    assert {a.path for a in root} == {"plots", "tables"} and all(a.is_dir for a in root)
    plots = [f for d in client.list_artifacts(run_id, "plots") for f in
             client.list_artifacts(run_id, d.path)]  # fmt: skip
    assert len(plots) == 110
    assert [a.path for a in client.list_artifacts(run_id, "tables")] == ["tables/table3.md"]
    _, inputs = _inputs(run_id)
    assert len(inputs) == 1
    dataset = inputs[0].dataset
    assert dataset.name == "covariances" and dataset.digest.startswith(cfg.result_hash())
    assert dataset.digest.endswith("-v1")  # the table's version when the run read it
    assert {t.key: t.value for t in inputs[0].tags}["mlflow.data.context"] == "evaluation"


def test_a_table2_run_logs_its_configuration_input_and_table(catalog):
    from neucov.learning.scoring import Table2Row

    cfg = catalog.config("test")
    rows = [Table2Row("mean covariance (train)", "baseline", 9.0, 1, 1, 1, 1, 10, 0)]
    run_id = tracking.log_table2(catalog, cfg, rows, "sim", "| method | KL |\n| mean | 9 |")
    run, inputs = _inputs(run_id)
    assert run.data.params["perturbation.n_trials"] == str(cfg.perturbation.n_trials)
    assert run.data.tags["neucov.config_hash"] == tracking.config_hash(cfg)
    assert len(inputs) == 1 and inputs[0].dataset.digest.endswith("-v1")
    paths = {a.path for a in mlflow.MlflowClient().list_artifacts(run_id, "tables")}
    assert paths == {"tables/table2.md"}
    text = mlflow.artifacts.load_text(f"{run.info.artifact_uri}/tables/table2.md")
    assert "| mean | 9 |" in text


def test_uris_are_never_taken_for_local_paths():
    assert not tracking._is_local_path("mlflow-artifacts:/1/abc/artifacts/model")
    assert not tracking._is_local_path("models:/neucov-covariance-scan@champion")
    assert not tracking._is_local_path("s3://bucket/models/m")
    assert tracking._is_local_path("/data/models/m") and tracking._is_local_path("models/m")
