"""MLflow for the covariance model: experiment, parameters, metrics, the logged pyfunc model,
its registration and the `champion` alias (the version with the best validation KL).

The tracking URI and the artifact location come from the catalog (``tracking``); the registered
name and alias from ``covariance_model``.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neucov.config import NeucovConfig, stable_hash
from neucov.learning.data import ScanPreparer
from neucov.learning.model import CovarianceNet

log = logging.getLogger(__name__)

EXPERIMENT = "neucov-covariance"
PRETRAIN_EXPERIMENT = "neucov-pretrain"
BEST_METRIC = "best_val_kl"
MAX_PARAM_LEN = 500  # MLflow's limit on a parameter value


def config_hash(cfg: NeucovConfig) -> str:
    """Hash of the whole configuration (every section), as logged with a run."""
    return stable_hash(cfg.model_dump(mode="json", exclude={"profile"}))


def flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, str]:
    """{"train": {"lr": 0.001}} -> {"train.lr": "0.001"}; values cut to MLflow's 500 chars."""
    out: dict[str, str] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = str(value)[:MAX_PARAM_LEN]
    return out


def use_catalog(catalog) -> None:
    """Point MLflow at the catalog's tracking URI."""
    import mlflow

    mlflow.set_tracking_uri(catalog.tracking_uri)


def experiment_id(name: str, artifact_location: str | None) -> str:
    """The experiment's id, created (with the catalog's artifact location) when missing."""
    import mlflow

    found = mlflow.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    location = None
    if artifact_location:
        location = Path(artifact_location).as_uri() if "://" not in artifact_location else None
        location = location or artifact_location
    return mlflow.create_experiment(name, artifact_location=location)


@contextmanager
def run(
    catalog, experiment: str, run_name: str | None = None, run_id: str | None = None
) -> Iterator[Any]:
    """An active MLflow run with system metrics (CPU, memory, GPU when present) sampled."""
    import mlflow

    use_catalog(catalog)
    exp = experiment_id(experiment, catalog.artifact_location)
    mlflow.set_system_metrics_sampling_interval(2)
    with mlflow.start_run(
        experiment_id=exp,
        run_name=None if run_id else run_name,
        run_id=run_id,
        log_system_metrics=True,
    ) as active:
        yield active


def log_config(cfg: NeucovConfig, tags: dict[str, str]) -> None:
    """The full configuration as flattened params, its hash, and config.json as an artifact."""
    import mlflow

    params = flatten(cfg.model_dump(mode="json"))
    items = sorted(params.items())
    for start in range(0, len(items), 90):  # log_batch takes at most 100 params
        mlflow.log_params(dict(items[start : start + 90]))
    mlflow.set_tags({"neucov.config_hash": config_hash(cfg), **tags})
    mlflow.log_text(cfg.model_dump_json(indent=2), "config.json")


def log_metrics(values: dict[str, float], step: int | None = None) -> None:
    import math

    import mlflow

    finite = {k: float(v) for k, v in values.items() if math.isfinite(v)}
    mlflow.log_metrics(finite, step=step)


@dataclass(frozen=True)
class LoggedModel:
    """A logged (and registered) model version; ``champion`` says whether the alias moved."""

    model_uri: str
    name: str
    version: str | None
    champion: bool


def model_requirements() -> list[str]:
    """What the logged model needs in a fresh environment: the versions of this one (torch as
    its public version: the CPU build's local label is not on PyPI)."""
    from importlib.metadata import version

    names = ["mlflow", "torch", "numpy", "pandas", "scipy", "pyarrow", "pydantic", "pyyaml"]
    return [f"{n}=={version(n).split('+')[0]}" for n in names]


def input_example(preparer: ScanPreparer, n_scans: int = 2, n_points: int = 256):
    """Two small synthetic scans (a batch of 2: the model takes any batch size)."""
    import numpy as np

    from neucov.flows.mlflow_model import scans_frame

    rng = np.random.default_rng(0)
    scans = []
    for _ in range(n_scans):
        points = rng.uniform(-20.0, 20.0, size=(n_points, 3)) * np.array([1.0, 1.0, 0.1])
        scans.append((points, rng.uniform(0.0, 1.0, n_points)))
    return scans_frame(scans)


def log_covariance_model(
    model: CovarianceNet,
    preparer: ScanPreparer,
    registered_name: str | None,
    name: str = "model",
) -> LoggedModel:
    """Log the model from code (`flows/mlflow_model_code.py` + the neucov package +
    weights.pt), with its real requirements, signature and an input example; registered when a
    name is given. Returns its URI (models:/m-...) and version."""
    import mlflow

    import neucov
    from neucov.flows.mlflow_model import WEIGHTS, save_weights, signature

    package = Path(neucov.__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        weights = save_weights(model, preparer, Path(tmp) / "weights.pt")
        info = mlflow.pyfunc.log_model(
            name=name,
            python_model=str(Path(__file__).resolve().parent / "mlflow_model_code.py"),
            code_paths=[str(package)],
            artifacts={WEIGHTS: str(weights)},
            signature=signature(),
            input_example=input_example(preparer),
            registered_model_name=registered_name,
            pip_requirements=model_requirements(),
        )
    version = None if info.registered_model_version is None else str(info.registered_model_version)
    return LoggedModel(info.model_uri, registered_name or "", version, False)


def champion_alias(alias: str, data_hash: str) -> str:
    """The alias of the best model trained on one dataset: `champion-<data hash>`.

    A model is only comparable with models trained and validated on the same covariance rows
    (the same config hash, which includes the start-distribution regime and the engine), so each
    data hash has its own champion; a simulator model never dethrones a KITTI one."""
    return f"{alias}-{data_hash}"


def champion_metric(client, name: str, alias: str) -> tuple[str | None, float, str | None]:
    """(version, best_val_kl, data hash tag) of the version the alias points at; (None, inf,
    None) when none."""
    from mlflow.exceptions import MlflowException

    try:
        mv = client.get_model_version_by_alias(name, alias)
    except MlflowException:
        return None, float("inf"), None
    metrics = client.get_run(mv.run_id).data.metrics
    data_hash = (mv.tags or {}).get("neucov.data_hash")
    if data_hash is None:  # versions registered before the tag existed: the run has it
        data_hash = client.get_run(mv.run_id).data.tags.get("neucov.data_hash")
    return str(mv.version), float(metrics.get(BEST_METRIC, float("inf"))), data_hash


def tag_version(name: str, version: str, tags: dict[str, str]) -> None:
    """Tags on the model version itself (data hash, regime, variant, ...), so the registry can
    be searched and compared without opening runs."""
    from mlflow import MlflowClient

    client = MlflowClient()
    for key, value in tags.items():
        client.set_model_version_tag(name, version, key, str(value))


def promote_if_better(name: str, alias: str, version: str, val_kl: float, data_hash: str) -> bool:
    """Move `champion-<data_hash>` to ``version`` when its validation KL beats that alias's
    current version (trained on the same data). The plain ``alias`` follows only when it is
    unset or points at a version trained on the same data; True when the per-data alias moved.
    """
    from mlflow import MlflowClient

    client = MlflowClient()
    per_data = champion_alias(alias, data_hash)
    current, current_kl, _ = champion_metric(client, name, per_data)
    if current is not None and not val_kl < current_kl:
        log.info(
            "%s@%s stays at version %s (its val KL %.4g; version %s has %.4g)",
            name, per_data, current, current_kl, version, val_kl,
        )  # fmt: skip
        return False
    client.set_registered_model_alias(name, per_data, version)
    log.info(
        "%s@%s -> version %s (val KL %.4g; previous champion %s had %.4g)",
        name, per_data, version, val_kl, current, current_kl,
    )  # fmt: skip
    plain, _, plain_hash = champion_metric(client, name, alias)
    if plain is None or plain_hash == data_hash:
        client.set_registered_model_alias(name, alias, version)
    else:
        log.info(
            "%s@%s stays at version %s: trained on other data (%s, not %s)",
            name, alias, plain, plain_hash, data_hash,
        )  # fmt: skip
    return True


def log_table_input(
    root: str, version: int | None, config_hash: str, sizes: dict[str, int]
) -> None:
    """The covariances table, at the version read, as the run's MLflow dataset input: the run
    names the exact state of the data (``neucov train --table-version V`` reads it again)."""
    import mlflow
    from mlflow.data.delta_dataset_source import DeltaDatasetSource
    from mlflow.data.meta_dataset import MetaDataset

    source = DeltaDatasetSource(path=str(root), delta_table_version=version)
    dataset = MetaDataset(
        source=source, name="covariances", digest=f"{config_hash}-v{version}"[:36]
    )
    mlflow.log_input(
        dataset,
        context="training",
        tags={"config_hash": config_hash, **{f"n_{k}": str(v) for k, v in sizes.items()}},
    )
    mlflow.set_tag("neucov.table_version", str(version))


TABLE2_EXPERIMENT = "neucov-table2"


def _slug(text: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def log_table2(catalog, cfg: NeucovConfig, rows, dataset: str) -> str:
    """Table 2 in its own run: every row's metrics, and each model's row also against the model
    it evaluates (MLflow's model-linked metrics: they show on the model's page). Returns the run
    id."""
    import mlflow

    with run(catalog, TABLE2_EXPERIMENT, f"table2-{cfg.result_hash()}") as active:
        mlflow.set_tags({"neucov.data_hash": cfg.result_hash(), "neucov.dataset": dataset})
        for r in rows:
            values = {
                "table2_kl": r.kl,
                "table2_mae": r.mae,
                "table2_mae_x": r.mae_x,
                "table2_mae_y": r.mae_y,
                "table2_mae_yaw": r.mae_yaw,
            }
            log_metrics({f"{_slug(r.method)}.{k}": v for k, v in values.items()})
            if r.model_uri:
                model_id = mlflow.models.get_model_info(r.model_uri).model_id
                finite = {k: float(v) for k, v in values.items() if v == v}
                mlflow.log_metrics(finite, model_id=model_id)
        return active.info.run_id
