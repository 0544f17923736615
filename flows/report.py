"""`build_report`: the results report from the catalog's tables (neucov.evaluation.report_build).

The edge's part: the catalog's table roots, the dataset's readers and segment labels, the Kalman
plots' folder, and the numbers that live only in MLflow (each model's run: its id, validation
and test KL). It is a plain function, not a flow: the report reads tables and draws, and runs in
seconds without a Prefect server; the pipeline calls it as its last step.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from neucov.config import NeucovConfig
from neucov.evaluation.report_build import Report, ReportSources, write_report
from neucov.flows.catalog import Catalog

log = logging.getLogger("neucov.report")

#: Metrics of a model's MLflow run carried into the report's header (neucov.flows.tracking
#: logs them when it trains the model).
RUN_METRICS = (
    "best_val_kl", "best_epoch", "test_kl", "test_kl_median", "test_kl_target",
    "test_kl_target_median",
)  # fmt: skip


def model_run(catalog: Catalog, model_uri: str) -> dict[str, Any]:
    """The model's MLflow run id and its RUN_METRICS; {} when the tracking store has no such
    model (the report is written either way)."""
    try:
        import mlflow

        from neucov.flows import tracking

        tracking.use_catalog(catalog)
        info = mlflow.models.get_model_info(model_uri)
        if not info.run_id:
            return {}
        metrics = mlflow.MlflowClient().get_run(info.run_id).data.metrics
    except Exception as exc:  # tracking is context, not a result: the tables hold the numbers
        log.warning("MLflow run of %s not found: %s: %s", model_uri, type(exc).__name__, exc)
        return {}
    return {
        "model_uri": model_uri,
        "run_id": info.run_id,
        **{k: metrics[k] for k in RUN_METRICS if k in metrics},
    }


def build_report(
    catalog: Catalog,
    cfg: NeucovConfig,
    dataset: str = "sim",
    output: str | Path | None = None,
    kf_config_hash: str | None = None,
) -> Report:
    """Write the report of profile ``cfg`` into ``output`` (default ${data_root}/reports/report)."""
    from neucov.icp.factory import engine_name
    from neucov.learning.table2 import frame_segments

    root = catalog.path(dataset)
    sources = ReportSources(
        profile=cfg.profile,
        config_hash=cfg.result_hash(),
        engine=engine_name(cfg.icp),
        tables=catalog.tables(),
        kf_config_hash=kf_config_hash,
        kl_direction=cfg.train.kl_direction,
        map_draws=cfg.local_map.map_draws,
        reader_for=lambda seq: catalog.open_sequence(dataset, seq),
        segments_for=lambda seq: frame_segments(root, seq),
        frames_root=catalog.path("reports") / "kalman",
        model_info=lambda uri: model_run(catalog, uri),
    )
    return write_report(sources, Path(output) if output else catalog.path("reports") / "report")
