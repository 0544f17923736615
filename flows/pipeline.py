"""`neucov_pipeline`: the whole DAG on one sequence, each stage a flow of its own.

simulate (the built-in LiDAR simulator; skipped for a dataset that already holds the sequence with
the same parameters) -> generate_covariances -> train_covariance_model -> evaluate_covariance_model
(Table 2) -> evaluate_kalman (Table 3) -> summary. Stages talk only through the catalog, so each
can also run alone (`neucov generate`, `neucov train`, ...).
"""

import json
import time
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact

from neucov.catalog import Catalog
from neucov.flows.evaluate import evaluate_kalman
from neucov.flows.generate import generate_covariances
from neucov.flows.train import evaluate_covariance_model, train_covariance_model


@task(name="simulate_sequence", task_run_name="simulate {sequence}")
def simulate_task(
    dataset: str, sequence: str, sim: dict[str, Any], catalog_file: str, data_root: str | None
) -> dict[str, Any]:
    from neucov.sim import simulate_sequence

    root = Catalog.load(catalog_file, data_root).path(dataset)
    info = root / "sequences" / sequence / "sim_info.json"
    if info.is_file() and json.loads(info.read_text()).get("parameters") == sim:
        get_run_logger().info("sequence %s already simulated with these parameters", sequence)
        return {"simulated": False, "root": str(root)}
    last = [0.0]

    def progress(done: int, total: int) -> None:
        if time.monotonic() - last[0] > 5 or done == total:
            last[0] = time.monotonic()
            get_run_logger().info("simulated %d/%d scans", done, total)

    result = simulate_sequence(root, sequence, progress=progress, **sim)
    return {
        "simulated": True,
        "root": str(root),
        "segments": {k: len(v) for k, v in result.segments.items()},
        "seconds": result.seconds,
    }


@flow(
    name="neucov_pipeline", log_prints=True, flow_run_name="pipeline {dataset}:{sequence} {profile}"
)
def neucov_pipeline(
    profile: str = "demo",
    dataset: str = "sim",
    sequence: str = "00",
    overrides: dict[str, Any] | None = None,
    simulate: bool = True,
    catalog_file: str | None = None,
    data_root: str | None = None,
) -> dict[str, Any]:
    """Run every stage on one sequence and return the summary (Tables 2 and 3, where to look)."""
    catalog = Catalog.load(catalog_file, data_root)
    cfg = catalog.config(profile, overrides)
    common = {
        "profile": profile,
        "overrides": overrides,
        "catalog_file": str(catalog.file),
        "data_root": data_root,
    }
    stages: dict[str, float] = {}

    def stage(name: str, fn, *args, **kwargs):
        print(f"[neucov] stage {len(stages) + 1}/5: {name}")
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        stages[name] = time.perf_counter() - t0
        return out

    if simulate:
        stage(
            "simulate",
            simulate_task,
            dataset,
            sequence,
            cfg.sim.model_dump(),
            str(catalog.file),
            data_root,
        )
    else:
        stages["simulate (skipped)"] = 0.0
    generated = stage(
        "generate covariances",
        generate_covariances,
        dataset=dataset,
        sequences=[sequence],
        **common,
    )
    trained = stage("train covariance model", train_covariance_model, dataset=dataset, **common)
    models = stage("evaluate model (Table 2)", evaluate_covariance_model, dataset=dataset, **common)
    kf_rows = stage(
        "Kalman filter (Table 3)",
        evaluate_kalman,
        dataset=dataset,
        sequences=[sequence],
        model_uri=trained["model_uri"],
        **common,
    )
    summary = summarise(catalog, generated, trained, models, kf_rows, stages)
    create_markdown_artifact(markdown=summary, key="neucov-pipeline", description="Summary")
    return {
        "markdown": summary,
        "generated": {k: v for k, v in generated.items() if k != "markdown"},
        "model_uri": trained["model_uri"],
        "table2": models["markdown"],
        "kf_rows": kf_rows,
        "stage_seconds": stages,
    }


def summarise(catalog: Catalog, generated, trained, models, kf_rows, stages) -> str:
    from neucov.evaluation import table_markdown

    table3 = table_markdown([r for r in kf_rows if r.get("skipped_reason") is None])
    skipped = [
        f"- {r['strategy']}: skipped, {r['skipped_reason']}"
        for r in kf_rows
        if r.get("skipped_reason")
    ]
    tracking = catalog.tracking_uri
    reports = catalog.path("reports")
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in stages.items())
    return "\n".join(
        [
            "# neucov pipeline",
            "",
            f"Covariances: {generated['done']} scans done, {generated['failed']} failed, "
            f"{generated['skipped']} already there (config `{generated['config_hash']}`), "
            f"splits {generated['splits']}.",
            f"Model: {trained['model_uri']} (best validation KL {trained['best_val_kl']:.4g}, "
            f"test KL {trained['test_kl']:.4g}).",
            "",
            "## Table 2: covariance prediction on the test split",
            "",
            models["markdown"],
            "",
            "## Table 3: Kalman filter with each measurement covariance",
            "",
            table3,
            *skipped,
            "",
            f"Stage times: {timing}.",
            "",
            "## Where to look next",
            "",
            f"- MLflow runs and the registered model: `mlflow ui --backend-store-uri {tracking}` "
            "(then http://127.0.0.1:5000)",
            '- SQL over the tables: `neucov sql "SELECT sequence, frame, cov_std_axes(cov) FROM '
            'covariances ORDER BY cov_std(cov, 0) DESC LIMIT 10"`',
            '- failures: `neucov sql "SELECT * FROM failures"`; Kalman results: '
            '`neucov sql "SELECT strategy, ade_m, fde_m, nees_mean, nis_mean FROM kf_results"`',
            f"- plots: {reports}/ (trajectories, errors, ellipses) and the MLflow artifacts",
        ]
    )
