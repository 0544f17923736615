"""Covariance-model flows: pre-train the backbone, train the covariance model, evaluate.

Each flow resolves the catalog and a profile at its entry, calls the learning stage
(`neucov.learning`, which never tracks) and tracks what it returns (`neucov.flows.tracking`:
the MLflow run, the logged and registered model, the champion alias).
"""

from __future__ import annotations

from typing import Any

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from neucov.flows import tracking
from neucov.flows.catalog import Catalog
from neucov.learning import evaluate_model
from neucov.learning.scoring import Table2


def _link_mlflow_run(run_id: str) -> None:
    """Link the MLflow run and this Prefect flow run both ways: tags on the MLflow run (flow run
    id, name and UI address) and a link artifact on the flow run."""
    import mlflow
    from prefect.artifacts import create_link_artifact
    from prefect.runtime import flow_run

    if flow_run.id is None:  # the flow's body called without the engine: no run to link
        return
    client = mlflow.MlflowClient()
    client.set_tag(run_id, "prefect.flow_run_id", str(flow_run.id))
    client.set_tag(run_id, "prefect.flow_run_name", str(flow_run.name))
    if flow_run.ui_url:
        client.set_tag(run_id, "prefect.flow_run_url", flow_run.ui_url)
    run = client.get_run(run_id)
    uri = mlflow.get_tracking_uri()
    link = (
        f"{uri.rstrip('/')}/#/experiments/{run.info.experiment_id}/runs/{run_id}"
        if uri.startswith("http")
        else f"{uri} run {run_id}"
    )
    create_link_artifact(link=link, link_text=f"MLflow run {run_id}", key="mlflow-run")


def _setup(profile: str, overrides: dict[str, Any] | None, catalog_file, data_root):
    catalog = Catalog.load(catalog_file, data_root)
    return catalog, catalog.config(profile, overrides)


@flow(name="pretrain_segmentation", log_prints=True, flow_run_name="pretrain {dataset} {profile}")
def pretrain_segmentation_flow(
    dataset: str = "sim",
    profile: str = "demo",
    overrides: dict[str, Any] | None = None,
    catalog_file: str | None = None,
    data_root: str | None = None,
) -> dict[str, Any]:
    """Segmentation pre-training of Cylinder3D; returns the backbone's model URI."""
    catalog, cfg = _setup(profile, overrides, catalog_file, data_root)
    run = tracking.track_pretraining(catalog, cfg, dataset)
    _link_mlflow_run(run.run_id)
    print(f"pre-trained backbone: {run.model_uri} ({run.weights_path})")
    return {
        "run_id": run.run_id,
        "model_uri": run.model_uri,
        "weights": str(run.weights_path),
        "history": run.history,
    }


@flow(name="train_covariance_model", log_prints=True, flow_run_name="train {dataset} {profile}")
def train_covariance_model(
    dataset: str = "sim",
    profile: str = "demo",
    overrides: dict[str, Any] | None = None,
    catalog_file: str | None = None,
    data_root: str | None = None,
    run_name: str | None = None,
    resume: bool = True,
) -> dict[str, Any]:
    """Train, log and register the configured covariance model."""
    catalog, cfg = _setup(profile, overrides, catalog_file, data_root)
    run = tracking.track_training(catalog, cfg, dataset, run_name=run_name, resume=resume)
    _link_mlflow_run(run.run_id)
    print(
        f"{run.trained.variant}: best val KL {run.trained.best_val_kl:.4g} (epoch {run.trained.best_epoch}), test KL "
        f"{run.trained.test.kl:.4g}; {run.model_uri} version {run.version} champion {run.champion}"
    )
    return {
        "run_id": run.run_id,
        "model_uri": run.model_uri,
        "version": run.version,
        "champion": run.champion,
        "best_val_kl": run.trained.best_val_kl,
        "test_kl": run.trained.test.kl,
    }


@flow(name="evaluate_covariance_model", log_prints=True, flow_run_name="table2 {dataset} {profile}")
def evaluate_covariance_model(
    dataset: str = "sim",
    profile: str = "demo",
    overrides: dict[str, Any] | None = None,
    model_uris: dict[str, str] | None = None,
    catalog_file: str | None = None,
    data_root: str | None = None,
) -> dict[str, Any]:
    """Table 2 on the test split; predictions go to the predictions table."""
    catalog, cfg = _setup(profile, overrides, catalog_file, data_root)
    result = table2(catalog, cfg, model_uris, dataset)
    table2_run = tracking.log_table2(catalog, cfg, result.rows, dataset)
    _link_mlflow_run(table2_run)
    create_markdown_artifact(
        markdown="# Covariance models (test split)\n\n" + result.markdown,
        key="covariance-models",
        description="Table 2",
    )
    print(result.markdown)
    return {
        "markdown": result.markdown,
        "rows": [r.__dict__ for r in result.rows],
        "prediction_files": [str(p) for p in result.prediction_files],
    }


def table2(
    catalog: Catalog, cfg, model_uris: dict[str, str] | None = None, dataset: str = "sim"
) -> Table2:
    """Table 2 of the given models (by default the best run of each variant in MLflow)."""
    from neucov.learning.table2 import frame_segments

    uris = model_uris if model_uris is not None else tracking.find_models(catalog, cfg)
    tracking.use_catalog(catalog)
    models = {variant: tracking.load_scan_model(uri) for variant, uri in uris.items()}
    return evaluate_model(
        catalog.store(),
        lambda seq: catalog.open_sequence(dataset, seq),
        cfg,
        models,
        segments_for=lambda seq: frame_segments(catalog.path(dataset), seq),
    )
