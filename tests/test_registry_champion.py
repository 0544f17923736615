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

    from neucov.training import tracking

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
    from neucov.training.tracking import promote_if_better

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
