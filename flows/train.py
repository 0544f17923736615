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
from neucov.flows.spec import RunSpec, run_namer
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


@flow(name="pretrain_segmentation", log_prints=True, flow_run_name=run_namer("pretrain"))
def pretrain_segmentation_flow(spec: RunSpec = RunSpec()) -> dict[str, Any]:
    """Segmentation pre-training of Cylinder3D; returns the backbone's model URI."""
    spec = spec.resolved()
    run = tracking.track_pretraining(spec.catalog(), spec.cfg, spec.dataset)
    _link_mlflow_run(run.run_id)
    print(f"pre-trained backbone: {run.model_uri} ({run.weights_path})")
    return {
        "run_id": run.run_id,
        "model_uri": run.model_uri,
        "weights": str(run.weights_path),
        "history": run.history,
    }


@flow(name="train_covariance_model", log_prints=True, flow_run_name=run_namer("train"))
def train_covariance_model(
    spec: RunSpec = RunSpec(),
    run_name: str | None = None,
    resume: bool = True,
    trust_model_code: bool = False,
) -> dict[str, Any]:
    """Train, log and register the configured covariance model (``trust_model_code``: an
    MLflow ``train.init_from`` may run its own code)."""
    spec = spec.resolved()
    run = tracking.track_training(
        spec.catalog(), spec.cfg, spec.dataset, run_name=run_name, resume=resume,
        trust_model_code=trust_model_code,
    )  # fmt: skip
    _link_mlflow_run(run.run_id)
    trained = run.trained
    if not trained.improved_over_init:
        print(
            f"WARNING: {trained.variant}: no trained epoch beat the initialisation (val score "
            f"{trained.best_val_score:.4g} at epoch {trained.best_epoch + 1} against "
            f"{trained.initial_val_score:.4g} as initialised); champion not moved"
        )
    print(
        f"{trained.variant}: best val KL {trained.best_val_kl:.4g} (epoch "
        f"{trained.best_epoch + 1}; as initialised {trained.initial_val_kl:.4g}), "
        f"test KL {trained.test.mean_kl(spec.cfg.train.kl_direction):.4g} "
        f"({spec.cfg.train.kl_direction}); calibration scale {trained.calibration.scale:.4g} "
        f"(validation mean NEES {trained.calibration.mean_nees_before:.3g} -> 6); "
        f"{run.model_uri} version {run.version} champion {run.champion}"
    )
    return {
        "run_id": run.run_id,
        "model_uri": run.model_uri,
        "version": run.version,
        "champion": run.champion,
        "best_epoch": trained.best_epoch,
        "best_val_kl": trained.best_val_kl,
        "initial_val_kl": trained.initial_val_kl,
        "improved_over_init": trained.improved_over_init,
        "calibration_scale": trained.calibration.scale,
        "test_kl": trained.test.mean_kl(spec.cfg.train.kl_direction),
    }


@flow(name="learning_curve", log_prints=True, flow_run_name=run_namer("curve"))
def learning_curve_flow(
    spec: RunSpec = RunSpec(), sizes: list[int] | None = None, seeds: list[int] | None = None
) -> dict[str, Any]:
    """Test KL against the number of training scans (neucov.learning.curve), tracked in MLflow.
    ``sizes`` default: four sizes doubling up to the training split's size."""
    spec = spec.resolved()
    if not sizes:
        n = spec.cfg.split.n_train
        sizes = sorted({max(1, n // 8), max(1, n // 4), max(1, n // 2), n})
    result = tracking.track_learning_curve(
        spec.catalog(), spec.cfg, list(sizes), list(seeds or [0]), spec.dataset
    )
    _link_mlflow_run(result.run_id)
    create_markdown_artifact(
        markdown="# Learning curve\n\n" + result.markdown, key="learning-curve",
        description="test KL against training scans",
    )  # fmt: skip
    print(result.markdown)
    print(f"plot: {result.plot}")
    return {
        "run_id": result.run_id,
        "markdown": result.markdown,
        "plot": str(result.plot),
        "points": [p.__dict__ for p in result.points],
    }


@flow(name="evaluate_covariance_model", log_prints=True, flow_run_name=run_namer("table2"))
def evaluate_covariance_model(
    spec: RunSpec = RunSpec(),
    model_uris: dict[str, str] | None = None,
    trust_model_code: bool = False,
) -> dict[str, Any]:
    """Table 2 on the test split; predictions go to the predictions table."""
    spec = spec.resolved()
    catalog = spec.catalog()
    result = table2(catalog, spec.cfg, model_uris, spec.dataset, trust_model_code)
    table2_run = tracking.log_table2(catalog, spec.cfg, result.rows, spec.dataset, result.markdown)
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
    catalog: Catalog,
    cfg,
    model_uris: dict[str, str] | None = None,
    dataset: str = "sim",
    trust_model_code: bool = False,
) -> Table2:
    """Table 2 of the given models (by default the best run of each variant in MLflow), each
    loaded from its plain files unless trusted (`tracking.load_scan_model`)."""
    from neucov.learning.table2 import frame_segments

    uris = model_uris if model_uris is not None else tracking.find_models(catalog, cfg)
    tracking.use_catalog(catalog)
    models = {
        variant: tracking.load_scan_model(uri, catalog, trust_model_code)
        for variant, uri in uris.items()
    }
    return evaluate_model(
        catalog.store(),
        lambda seq: catalog.open_sequence(dataset, seq),
        cfg,
        models,
        segments_for=lambda seq: frame_segments(catalog.path(dataset), seq),
    )
