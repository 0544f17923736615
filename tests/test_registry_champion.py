"""The champion alias on a real MLflow registry (SQLite store): chosen among the versions
trained on the same covariances (data hash), never across datasets."""

from __future__ import annotations

import pytest


@pytest.fixture
def registry(tmp_path, monkeypatch):
    import mlflow

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    client = mlflow.MlflowClient()
    client.create_registered_model("m")
    exp = mlflow.create_experiment("e", artifact_location=(tmp_path / "art").as_uri())
    yield client, exp
    mlflow.set_tracking_uri(None)


def _version(client, exp, val_kl: float, data_hash: str) -> str:
    import mlflow

    from neucov.flows import tracking

    with mlflow.start_run(experiment_id=exp) as run:
        mlflow.log_metric(tracking.BEST_METRIC, val_kl)
        mlflow.set_tag("neucov.data_hash", data_hash)
    mv = client.create_model_version(
        "m", source=f"{run.info.artifact_uri}/model", run_id=run.info.run_id
    )
    tracking.tag_version("m", str(mv.version), {"neucov.data_hash": data_hash})
    return str(mv.version)


def _alias(client, alias: str) -> str | None:
    from mlflow.exceptions import MlflowException

    try:
        return str(client.get_model_version_by_alias("m", alias).version)
    except MlflowException:
        return None


def test_champion_is_chosen_among_models_of_the_same_data(registry):
    from neucov.flows.tracking import promote_if_better

    client, exp = registry
    v1 = _version(client, exp, 5.0, "kitti")
    assert promote_if_better("m", "champion", v1, 5.0, "kitti")
    assert _alias(client, "champion-kitti") == v1 and _alias(client, "champion") == v1
    # A simulator model with a much lower KL does not dethrone the KITTI one...
    v2 = _version(client, exp, 1.0, "sim")
    assert promote_if_better("m", "champion", v2, 1.0, "sim")
    assert _alias(client, "champion-sim") == v2 and _alias(client, "champion") == v1
    # ... a worse KITTI model does not either, a better one does (both aliases).
    v3 = _version(client, exp, 7.0, "kitti")
    assert not promote_if_better("m", "champion", v3, 7.0, "kitti")
    assert _alias(client, "champion-kitti") == v1
    v4 = _version(client, exp, 3.0, "kitti")
    assert promote_if_better("m", "champion", v4, 3.0, "kitti")
    assert _alias(client, "champion-kitti") == v4 and _alias(client, "champion") == v4
    assert _alias(client, "champion-sim") == v2
    assert client.get_model_version("m", v4).tags["neucov.data_hash"] == "kitti"
    # A lower KL whose training never beat its initialisation does not become champion.
    v5 = _version(client, exp, 0.5, "kitti")
    assert not promote_if_better("m", "champion", v5, 0.5, "kitti", improved_over_init=False)
    assert _alias(client, "champion-kitti") == v4 and _alias(client, "champion") == v4
    assert client.get_model_version("m", v5).tags["neucov.improved_over_init"] == "false"


@pytest.fixture
def logged_model(registry, tmp_path):
    """(client, a tiny covariance model logged to the registry's experiment, a catalog)."""
    import mlflow
    import torch

    from neucov.config import ModelConfig
    from neucov.flows import tracking
    from neucov.flows.catalog import Catalog
    from neucov.learning.data import ScanPreparer
    from neucov.learning.model import build_model

    client, exp = registry
    torch.manual_seed(0)
    model = build_model(ModelConfig(size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8))
    with mlflow.start_run(experiment_id=exp):
        logged = tracking.log_covariance_model(model, ScanPreparer(0.8), None)
    return client, logged, Catalog.load(None, tmp_path / "data")


def test_table2_metrics_are_logged_against_the_model_they_evaluate(logged_model):
    import mlflow

    from neucov.flows import tracking
    from neucov.learning.scoring import Table2Row

    client, logged, catalog = logged_model
    cfg = catalog.config("test")
    rows = [
        Table2Row(
            "Cylinder3D", "model", 6.5, 0.1, 0.2, 0.3, 0.4, 10, 0, model_uri=logged.model_uri
        ),
        Table2Row("mean covariance (train)", "baseline", 9.0, 1, 1, 1, 1, 10, 0),
    ]
    run_id = tracking.log_table2(catalog, cfg, rows, "sim")
    on_model = mlflow.get_logged_model(logged.model_uri.removeprefix("models:/")).metrics
    assert {m.key: m.value for m in on_model}["table2_kl"] == 6.5
    assert {m.run_id for m in on_model} == {run_id}
    metrics = client.get_run(run_id).data.metrics
    assert (
        metrics["Cylinder3D.table2_kl"] == 6.5 and metrics["mean_covariance_train.table2_kl"] == 9
    )


def test_kalman_metrics_of_the_predicted_strategy_are_logged_against_the_model(logged_model):
    import mlflow

    from neucov.flows import tracking

    client, logged, catalog = logged_model
    rows = [
        {"sequence": "05", "strategy": "icp_only", "ade_m": 0.02, "fde_m": 0.03},
        {"sequence": "05", "strategy": "predicted", "ade_m": 0.015, "fde_m": 0.01,
         "nees_mean": 5.8, "nis_mean": float("nan")},
    ]  # fmt: skip
    run_id = tracking.log_evaluation_run(
        catalog, {"profile": "test"}, rows, run_name="k", model_uri=logged.model_uri
    )
    on_model = mlflow.get_logged_model(logged.model_uri.removeprefix("models:/")).metrics
    values = {m.key: m.value for m in on_model}
    assert values == {
        "kalman.05.predicted.ade_m": 0.015,
        "kalman.05.predicted.fde_m": 0.01,
        "kalman.05.predicted.nees_mean": 5.8,
    }
    assert {m.run_id for m in on_model} == {run_id}
    run_metrics = client.get_run(run_id).data.metrics
    assert run_metrics["05.icp_only.ade_m"] == 0.02 and run_metrics["05.predicted.ade_m"] == 0.015


def test_a_logged_model_carries_its_calibration_and_its_initial_state(registry, tmp_path):
    """What the Kalman stage loads (tracking.load_scan_model): the calibration scale of the
    trained and of the initial state, and the model as initialised predicting as it did."""
    import mlflow
    import numpy as np
    import torch

    from neucov.config import ModelConfig
    from neucov.flows import tracking
    from neucov.learning.data import ScanPreparer
    from neucov.learning.inference import predict_covariances
    from neucov.learning.model import build_model

    _, exp = registry
    cfg = ModelConfig(size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8)
    torch.manual_seed(0)
    start = build_model(cfg)
    model = build_model(cfg)
    with torch.no_grad():
        for p in model.head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model.initial_state = start.state_dict()
    model.calibration = {"trained": {"scale": 1.7}, "initial": {"scale": 0.6}}
    with mlflow.start_run(experiment_id=exp):
        logged = tracking.log_covariance_model(model, ScanPreparer(0.8), None)
    loaded = tracking.load_scan_model(logged.model_uri)
    assert loaded.calibration_scale == 1.7 and loaded.untrained.calibration_scale == 0.6
    rng = np.random.default_rng(0)
    raw = [(rng.uniform(-20, 20, (400, 3)) * [1, 1, 0.1], rng.uniform(0, 1, 400)) for _ in "ab"]
    prep = ScanPreparer(0.8)
    expected = predict_covariances(start, [prep(*r) for r in raw])
    np.testing.assert_allclose(loaded.untrained.predict(raw), expected, rtol=1e-5)
    assert not np.allclose(loaded.predict(raw), expected, rtol=1e-3)
