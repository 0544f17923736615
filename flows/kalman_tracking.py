"""MLflow logging of a Kalman filter evaluation (optional: a missing mlflow is reported, not fatal).

One run per call in the experiment (default "neucov-kalman"): the parameters, one metric per
(sequence, strategy, quantity) named ``<sequence>[.s<seed>].<strategy>.<ade_m|fde_m|nees_mean|
nis_mean>``, the repetition summary ``runs.<strategy>.<n_runs|ade_mean_runs_m|ade_ci95_low_m|
ade_ci95_high_m>``, and the files given as artifacts (plots, the markdown table).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

EXPERIMENT = "neucov-kalman"


def metric_items(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Finite metrics of kf_results-like rows (with "sequence" and optional "nis_mean")."""
    out = {}
    for r in rows:
        run = str(r.get("sequence", "all")) + (f".s{r['seed']}" if r.get("seed") else "")
        for key in ("ade_m", "fde_m", "nees_mean", "nees_frac_inside", "nis_mean"):
            value = r.get(key)
            if value is not None and math.isfinite(value):
                out[f"{run}.{r['strategy']}.{key}"] = float(value)
        # Repetition summary (the same on every run's row): mean over runs and 95% interval.
        for key in ("n_runs", "ade_mean_runs_m", "ade_ci95_low_m", "ade_ci95_high_m"):
            value = r.get(key)
            if value is not None and math.isfinite(value):
                out[f"runs.{r['strategy']}.{key}"] = float(value)
    return out


def log_evaluation_run(
    tracking_uri: str,
    params: Mapping[str, Any],
    rows: Sequence[Mapping[str, Any]],
    artifacts: Sequence[str | Path] = (),
    experiment: str = EXPERIMENT,
    run_name: str | None = None,
    artifact_location: str | None = None,
) -> str | None:
    """Log one evaluation to MLflow; returns the run id, or None when mlflow is not installed.

    Parameters
    ----------
    tracking_uri : the catalog's tracking URI (sqlite:///... or http://...).
    params : flat parameters (values are stringified, 500 characters at most each).
    rows : rows as for :func:`metric_items`.
    artifacts : files to attach.
    experiment : experiment name; created (with artifact_location) when missing.
    """
    try:
        import mlflow
    except ImportError:
        log.warning("mlflow is not installed; the evaluation is not tracked")
        return None
    if tracking_uri.startswith("sqlite:///"):
        Path(tracking_uri[len("sqlite:///") :]).parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    client = mlflow.MlflowClient(tracking_uri=tracking_uri)
    found = client.get_experiment_by_name(experiment)
    experiment_id = (
        found.experiment_id
        if found is not None
        else client.create_experiment(experiment, artifact_location=artifact_location)
    )
    run = client.create_run(experiment_id, run_name=run_name)
    run_id = run.info.run_id
    try:
        for key, value in params.items():
            client.log_param(run_id, key, str(value)[:500])
        for key, value in metric_items(rows).items():
            client.log_metric(run_id, key, value)
        for path in artifacts:
            client.log_artifact(run_id, str(path))
    except Exception:
        client.set_terminated(run_id, status="FAILED")
        raise
    client.set_terminated(run_id, status="FINISHED")
    return run_id
