"""The one MLflow module: the covariance model's runs (parameters, metrics, the logged model,
its registration and the per-data `champion` alias), pre-training, Table 2 and the Kalman
evaluation, and loading a logged model back for the library (`load_scan_model`).

The tracking URI and the artifact location come from the catalog (``tracking``); the registered
names (one per variant), the alias and the trusted registries from ``covariance_model``. A model
loads from its model.json and weights.pt (`neucov.learning.model_files`); its pyfunc, which runs
the code the model ships, only when trusted (`is_trusted`).
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import pandas as pd

from neucov.config import NeucovConfig, stable_hash
from neucov.learning.data import ScanPreparer
from neucov.learning.model import CovarianceNet
from neucov.learning.predictor import RawScans, ScanCovarianceModel, untrained_model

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
    mlflow.set_tracking_uri(catalog.tracking_uri)


def experiment_id(name: str, artifact_location: str | None) -> str:
    """The experiment's id, created (with the catalog's artifact location) when missing."""
    found = mlflow.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    location = None
    if artifact_location:
        # A local folder becomes a file URI; any URI (s3://, mlflow-artifacts:/) stays as it is.
        location = (
            Path(artifact_location).resolve().as_uri()
            if _is_local_path(artifact_location)
            else artifact_location
        )
    return mlflow.create_experiment(name, artifact_location=location)


@contextmanager
def run(
    catalog,
    experiment: str,
    run_name: str | None = None,
    run_id: str | None = None,
    system_metrics: bool = True,
) -> Iterator[Any]:
    """An active MLflow run, by default with system metrics (CPU, memory, GPU when present)."""
    use_catalog(catalog)
    exp = experiment_id(experiment, catalog.artifact_location)
    if system_metrics:
        mlflow.set_system_metrics_sampling_interval(2)
    with mlflow.start_run(
        experiment_id=exp,
        run_name=None if run_id else run_name,
        run_id=run_id,
        log_system_metrics=system_metrics,
    ) as active:
        yield active


def _log_flat_params(params: dict[str, Any]) -> None:
    """Flat parameters, each value cut to MLflow's length limit, in batches it accepts."""
    items = sorted((k, str(v)[:MAX_PARAM_LEN]) for k, v in params.items())
    for start in range(0, len(items), 90):  # log_batch takes at most 100 params
        mlflow.log_params(dict(items[start : start + 90]))


def log_config(cfg: NeucovConfig, tags: dict[str, str]) -> None:
    """The full configuration as flattened params, its hash, and config.json as an artifact."""
    _log_flat_params(flatten(cfg.model_dump(mode="json")))
    mlflow.set_tags({"neucov.config_hash": config_hash(cfg), **tags})
    mlflow.log_text(cfg.model_dump_json(indent=2), "config.json")


def log_metrics(values: dict[str, float], step: int | None = None) -> None:
    import math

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


def input_example(
    preparer: ScanPreparer, n_scans: int = 2, n_points: int = 256, closed_form: bool = False
):
    """Two small synthetic scans (a batch of 2: the model takes any batch size), with a
    closed-form covariance each for a hybrid model."""
    rng = np.random.default_rng(0)
    scans = []
    for _ in range(n_scans):
        points = rng.uniform(-20.0, 20.0, size=(n_points, 3)) * np.array([1.0, 1.0, 0.1])
        scans.append((points, rng.uniform(0.0, 1.0, n_points)))
    C = None
    if closed_form:
        C = np.broadcast_to(np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6]), (n_scans, 6, 6))
    return scans_frame(scans, C)


def model_settings(cfg: NeucovConfig | None) -> dict[str, Any]:
    """What model.json records beside the network: the ICP and local-map settings a hybrid's
    closed form is computed with, the start-distribution regime and the data hash."""
    if cfg is None:
        return {}
    return {
        "icp": cfg.icp.model_dump(mode="json"),
        "local_map": cfg.local_map.model_dump(mode="json"),
        "regime": cfg.perturbation.regime,
        "data_hash": cfg.result_hash(),
    }


def log_covariance_model(
    model: CovarianceNet,
    preparer: ScanPreparer,
    registered_name: str | None,
    name: str = "model",
    settings: dict[str, Any] | None = None,
) -> LoggedModel:
    """Log the model from code (`flows/mlflow_model_code.py` + the neucov package) with its
    plain files (model.json + weights.pt, which neucov's loader reads without running any code),
    its real requirements, its variant's signature and an input example; registered when a name
    is given. Returns its URI (models:/m-...) and version."""
    import neucov
    from neucov.learning.model_files import variant_of, write_model_files

    package = Path(neucov.__file__).resolve().parent
    variant = variant_of(model)
    with tempfile.TemporaryDirectory() as tmp:
        files = write_model_files(model, preparer, Path(tmp), settings)
        info = mlflow.pyfunc.log_model(
            name=name,
            python_model=str(Path(__file__).resolve().parent / "mlflow_model_code.py"),
            code_paths=[str(package)],
            artifacts={key: str(path) for key, path in files.items()},
            signature=signature(variant),
            input_example=input_example(preparer, closed_form=variant != "scan"),
            registered_model_name=registered_name,
            pip_requirements=model_requirements(),
            metadata={"neucov.variant": variant},
        )
    version = None if info.registered_model_version is None else str(info.registered_model_version)
    return LoggedModel(info.model_uri, registered_name or "", version, False)


def champion_alias(alias: str, data_key: str) -> str:
    """The alias of the best model trained on one dataset: `champion-<first 8 of the data
    hash>` (and the KL-direction suffix of `model_data_key`, when there is one).

    A model is only comparable with models trained and validated on the same covariance rows
    (the same config hash, which includes the start-distribution regime and the engine), so each
    data hash has its own champion; a simulator model never dethrones a KITTI one."""
    data_hash, sep, rest = data_key.partition("-")
    return f"{alias}-{data_hash[:8]}{sep}{rest}"


def registered_name(catalog, variant: str) -> str:
    """The registered model of a variant ("scan" or "hybrid"): the catalog's
    ``covariance_model.names``. Each variant has its own name, so `@champion` of a name is
    always a model with that name's input contract."""
    from neucov.errors import ConfigError

    names = catalog.entry("covariance_model").get("names") or {}
    if variant not in names:
        raise ConfigError(
            f"covariance_model.names has no {variant!r} entry (it names {sorted(names)})"
        )
    return str(names[variant])


def model_data_key(cfg: NeucovConfig) -> str:
    """What makes two runs' validation KLs comparable: the data hash, the KL direction they
    were scored in when it is not the paper's (a KL(Y || Y_hat) of 9 and a KL(Y_hat || Y) of 2.3
    measure different things) and the targets when they are not the table's Y
    (``train.target``). The per-data champion alias is keyed by it."""
    direction = cfg.train.kl_direction
    key = cfg.result_hash() + ("" if direction == "prediction_to_target" else "-kl-target")
    return key + ("" if cfg.train.target == "all_draws" else "-filter-draw")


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


def promote_if_better(
    name: str,
    alias: str,
    version: str,
    val_kl: float,
    data_hash: str,
    improved_over_init: bool = True,
) -> bool:
    """Move `champion-<data_hash>` to ``version`` when its validation KL beats that alias's
    current version (trained on the same data). The plain ``alias`` follows only when it is
    unset or points at a version trained on the same data; True when the per-data alias moved.
    A version whose training never beat its initialisation (``improved_over_init`` False) is
    tagged ``neucov.improved_over_init=false`` and never becomes champion.
    """
    from mlflow import MlflowClient

    client = MlflowClient()
    per_data = champion_alias(alias, data_hash)
    if not improved_over_init:
        client.set_model_version_tag(name, version, "neucov.improved_over_init", "false")
        log.warning(
            "%s version %s: no trained epoch beat the initialisation; %s is not moved",
            name, version, per_data,
        )  # fmt: skip
        return False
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
    root: str,
    version: int | None,
    config_hash: str,
    sizes: dict[str, int],
    context: str = "training",
) -> None:
    """The covariances table, at the version read, as the run's MLflow dataset input: the run
    names the exact state of the data (``neucov train --table-version V`` reads it again)."""
    from mlflow.data.delta_dataset_source import DeltaDatasetSource
    from mlflow.data.meta_dataset import MetaDataset

    source = DeltaDatasetSource(path=str(root), delta_table_version=version)
    dataset = MetaDataset(
        source=source, name="covariances", digest=f"{config_hash}-v{version}"[:36]
    )
    mlflow.log_input(
        dataset,
        context=context,
        tags={"config_hash": config_hash, **{f"n_{k}": str(v) for k, v in sizes.items()}},
    )
    mlflow.set_tag("neucov.table_version", str(version))


TABLE2_EXPERIMENT = "neucov-table2"
#: Artifact folders by file type: a run's files are never logged flat at its root.
ARTIFACT_FOLDERS = {".png": "plots", ".svg": "plots", ".pdf": "plots", ".md": "tables",
                    ".csv": "tables", ".json": "tables", ".parquet": "tables"}  # fmt: skip


def artifact_folder(path: str | Path) -> str:
    """The run folder a file is logged under (plots/, tables/, else files/)."""
    return ARTIFACT_FOLDERS.get(Path(path).suffix.lower(), "files")


def log_files(paths) -> None:
    """Log files into their type's folder (`artifact_folder`), keeping each one's parent
    folder name when files of the same name come from several folders (per-seed plots)."""
    paths = [Path(p) for p in paths]
    names = [p.name for p in paths]
    for path in paths:
        folder = artifact_folder(path)
        if names.count(path.name) > 1:
            folder = f"{folder}/{path.parent.name}"
        mlflow.log_artifact(str(path), folder)


def log_covariances_input(catalog, cfg: NeucovConfig, context: str) -> None:
    """The covariances table a run read (its current Delta version and the configuration's
    data hash) as the run's MLflow dataset input."""
    from neucov import tables

    root = catalog.table_uri("covariances")
    try:
        version = tables.version(root)
    except Exception:  # a run over data that has no covariances table yet: nothing read
        version = None
    log_table_input(root, version, cfg.result_hash(), {}, context=context)


def _slug(text: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def log_table2(catalog, cfg: NeucovConfig, rows, dataset: str, markdown: str | None = None) -> str:
    """Table 2 in its own run: the configuration, the covariances table read (dataset input),
    every row's metrics, each model's row also against the model it evaluates (MLflow's
    model-linked metrics: they show on the model's page), and the table as
    tables/table2.md. Returns the run id."""
    with run(catalog, TABLE2_EXPERIMENT, f"table2-{cfg.result_hash()}") as active:
        log_config(cfg, {"neucov.data_hash": cfg.result_hash(), "neucov.dataset": dataset})
        log_covariances_input(catalog, cfg, "evaluation")
        if markdown is not None:
            mlflow.log_text(markdown + "\n", "tables/table2.md")
        for r in rows:
            values = {
                "table2_kl": r.kl,
                "table2_kl_median": r.kl_median,
                "table2_kl_target": r.kl_target_mean,
                "table2_kl_target_median": r.kl_target_median,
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


# -- the logged model's interface ---------------------------------------------------------------


def scans_frame(scans: RawScans, closed_forms: np.ndarray | None = None) -> pd.DataFrame:
    """The pyfunc input for [(points (N, 3), reflectance (N,) or None), ...] and, for a hybrid
    model, each scan's (6, 6) closed form at its ICP result."""
    columns = {
        "points": [np.asarray(p, dtype=np.float64).reshape(-1) for p, _ in scans],
        "reflectance": [
            np.zeros(len(p)) if r is None else np.asarray(r, dtype=np.float64).reshape(-1)
            for p, r in scans
        ],
    }
    if closed_forms is not None:
        columns["closed_form"] = [np.asarray(c, dtype=np.float64).reshape(36) for c in closed_forms]
    return pd.DataFrame(columns)


def signature(variant: str = "scan"):
    """The logged model's signature for its variant (flows/mlflow_model_code.py documents it):
    a scan-only model needs the points alone; a hybrid needs the closed form at the scan's ICP
    result too (required), or the prior map it computes it from."""
    from mlflow.models import ModelSignature
    from mlflow.types.schema import Array, ColSpec, Schema, TensorSpec

    columns = [
        ColSpec(Array("double"), "points"),
        ColSpec(Array("double"), "reflectance", required=False),
    ]
    if variant != "scan":
        columns += [
            ColSpec(Array("double"), "closed_form"),
            ColSpec(Array("double"), "map_points", required=False),
            ColSpec(Array("double"), "T_world_scan_init", required=False),
        ]
    return ModelSignature(
        inputs=Schema(columns), outputs=Schema([TensorSpec(np.dtype("float64"), (-1, 36))])
    )


def model_variant(cfg: NeucovConfig) -> str:
    """The configured model's variant: "scan", "hybrid" (the Hessian's covariance beside the
    scan) or "regrid" (the shifted grids')."""
    from neucov.learning.model_files import variant_name

    return variant_name(cfg.model.closed_form_input)


def model_regime(model_uri: str) -> str | None:
    """The start-distribution regime a logged model was trained under (its run's
    ``neucov.regime`` tag), or None for a model logged before regimes were recorded (or a
    folder outside any run)."""
    try:
        info = mlflow.models.get_model_info(model_uri)
    except Exception:  # MLflow raises several types for a folder it does not know
        return None
    if not info.run_id:
        return None
    try:
        return mlflow.MlflowClient().get_run(info.run_id).data.tags.get("neucov.regime")
    except Exception:  # a folder copied from another tracking store: its run is not here
        return None


# -- loading a model: plain files by default, its code only when trusted -------------------------


def _is_local_path(uri: str) -> bool:
    """A path on this machine, not a URI (``models:/``, ``mlflow-artifacts:/``, ``s3://``...)."""
    import re

    return re.match(r"^[A-Za-z][A-Za-z0-9+.-]+:", uri) is None


def is_trusted(uri: str, catalog=None, trust_model_code: bool = False) -> bool:
    """Whether a model's own code may run when it loads: with ``trust_model_code`` (the
    user's explicit ``--trust-model-code``), or when it comes from a registry the catalog names
    in ``covariance_model.trusted_registries`` (a tracking URI: its ``models:/`` and ``runs:/``
    URIs; or an artifact URI prefix such as ``s3://models/``)."""
    if trust_model_code:
        return True
    if catalog is None:
        return False
    listed = catalog.entry("covariance_model").get("trusted_registries") or []
    trusted = [str(t).rstrip("/") for t in listed if str(t)]
    if not trusted:
        return False
    if uri.startswith(("models:/", "runs:/")):
        return catalog.tracking_uri.rstrip("/") in trusted
    if _is_local_path(uri) or uri.startswith("file:"):
        from urllib.parse import unquote, urlparse

        path = unquote(urlparse(uri).path) if uri.startswith("file:") else uri
        uri = Path(path).resolve().as_uri()  # no ../ walks out of a trusted folder
    return any(uri == t or uri.startswith(t + "/") for t in trusted)


@contextmanager
def model_folder(uri: str) -> Iterator[Path]:
    """The model's files on this machine while the block runs: a local folder as it is, any
    other URI (``models:/``, ``runs:/``, ``mlflow-artifacts:``, ``s3://``, ``file://``) downloaded
    through MLflow's artifact repositories into a temporary folder, removed afterwards (the
    network is in memory by then). Downloading runs nothing."""
    import shutil

    from neucov.errors import DataError

    if _is_local_path(uri):
        path = Path(uri)
        if not path.is_dir():
            raise DataError("no model folder there", path=path)
        yield path
        return
    tmp = tempfile.mkdtemp(prefix="neucov-model-")
    try:
        try:
            folder = mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=tmp)
        except Exception as exc:  # MLflow raises several types for an unknown URI or alias
            raise DataError(
                f"model {uri!r} does not download: {type(exc).__name__}: {exc}"
            ) from None
        yield Path(folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def check_model_source(uri: str, catalog, trust_model_code: bool = False) -> None:
    """Refuse, before any work starts, a model that would only load by running its code
    (UntrustedModelError naming the file); nothing when it is trusted or a checkpoint path.
    Reads the folder's MLmodel and file names only."""
    from neucov.learning.model_files import neucov_files
    from neucov.learning.warmstart import is_model_uri

    local_model = _is_local_path(uri) and (Path(uri) / "MLmodel").is_file()
    if is_trusted(uri, catalog, trust_model_code) or not (is_model_uri(uri) or local_model):
        return
    use_catalog(catalog)
    with model_folder(uri) as folder:
        neucov_files(folder, uri)


def _pyfunc_scan_model(model_uri: str) -> ScanCovarianceModel:
    """The model through its MLflow pyfunc (runs the code the model ships: trusted only)."""
    model = mlflow.pyfunc.load_model(model_uri)
    wrapped = model.unwrap_python_model()
    weights = getattr(wrapped, "weights", None)
    regime = model_regime(model_uri)
    return ScanCovarianceModel(
        model_uri,
        regime,
        lambda raw, closed_forms=None: np.asarray(
            model.predict(scans_frame(raw, closed_forms))
        ).reshape(-1, 6, 6),
        getattr(weights, "closed_form_input", None),
        getattr(weights, "calibration_scale", 1.0),
        untrained_model(weights, model_uri, regime),
        getattr(weights, "settings", None),
    )


def load_scan_model(
    model_uri: str, catalog=None, trust_model_code: bool = False
) -> ScanCovarianceModel:
    """A logged covariance model as the library takes it (raw scans in, (B, 6, 6) out).

    By default the network is rebuilt by neucov from the model's model.json and weights.pt
    (`neucov.learning.model_files`): nothing the model folder ships is unpickled or run, and a
    folder that only loads by running its code is refused (UntrustedModelError, naming the
    file). The MLflow pyfunc, which runs the folder's code, is used only when the model is
    trusted (`is_trusted`)."""
    from neucov.learning.predictor import scan_model_from_folder

    if is_trusted(model_uri, catalog, trust_model_code):
        return _pyfunc_scan_model(model_uri)
    with model_folder(model_uri) as folder:
        return scan_model_from_folder(folder, model_uri, model_regime(model_uri))


def registered_model_uri(catalog, data_hash: str | None = None, variant: str = "scan") -> str:
    """``models:/<name>@<alias>`` of the catalog's registered model of a variant; with a data
    hash the champion trained on those covariances (``@<alias>-<first 8 of data_hash>``)."""
    entry = catalog.entry("covariance_model")
    alias = str(entry.get("alias", "champion"))
    if data_hash:
        alias = champion_alias(alias, data_hash)
    return f"models:/{registered_name(catalog, variant)}@{alias}"


def init_state(source: str, catalog=None, trust_model_code: bool = False):
    """The state dict ``train.init_from`` names: an MLflow model URI or folder of a model logged
    by neucov (its weights.pt, read as tensors only; its code runs only when trusted), or a
    checkpoint path (read by the library)."""
    import torch

    from neucov.errors import DataError
    from neucov.learning.model_files import load_model_folder
    from neucov.learning.warmstart import checkpoint_state_dict, is_model_uri

    local_model = _is_local_path(source) and (Path(source) / "MLmodel").is_file()
    if not (is_model_uri(source) or local_model):
        return checkpoint_state_dict(source)
    if not is_trusted(source, catalog, trust_model_code):
        with model_folder(source) as folder:
            return load_model_folder(folder, source).model.state_dict()
    try:
        wrapper = mlflow.pyfunc.load_model(source).unwrap_python_model()
    except Exception as exc:  # MLflow raises several types for an unknown URI
        raise DataError(f"init_from: cannot load MLflow model {source!r}: {exc}") from exc
    model = getattr(wrapper, "model", None)
    if not isinstance(model, torch.nn.Module):
        raise DataError(f"init_from: {source!r} is not a neucov model")
    return model.state_dict()


def find_models(catalog, cfg: NeucovConfig) -> dict[str, str]:
    """variant -> model URI of the run with the best validation KL per variant, among the runs
    of the covariance experiment trained on this configuration's data and scored in its KL
    direction (`train.kl_direction`)."""
    from neucov.learning.scoring import VARIANTS

    use_catalog(catalog)
    exp = mlflow.get_experiment_by_name(EXPERIMENT)
    if exp is None:
        return {}
    runs = mlflow.search_runs(
        [exp.experiment_id],
        filter_string=f"tags.`neucov.data_hash` = '{cfg.result_hash()}'",
        output_format="list",
    )
    best: dict[str, tuple[float, str]] = {}
    for r in runs:
        variant, uri = r.data.tags.get("neucov.variant"), r.data.tags.get("neucov.model_uri")
        kl = r.data.metrics.get(BEST_METRIC)
        if r.data.tags.get("neucov.kl_direction", "prediction_to_target") != (
            cfg.train.kl_direction
        ):
            continue  # scored in the other KL direction: not comparable
        if variant and uri and kl is not None and kl < best.get(variant, (np.inf, ""))[0]:
            best[variant] = (kl, uri)
    return {v: best[v][1] for v in VARIANTS if v in best}


# -- the Kalman filter evaluation ---------------------------------------------------------------

KALMAN_EXPERIMENT = "neucov-kalman"
#: The strategies whose covariances come from a learned model.
MODEL_STRATEGIES = ("predicted", "fixed_predicted")


def metric_items(rows) -> dict[str, float]:
    """Finite metrics of kf_results-like rows (with "sequence" and optional "nis_mean"), named
    ``<sequence>[.s<seed>].<strategy>.<ade_m|fde_m|nees_mean|nees_frac_inside|nis_mean>``, and
    the repetition summary ``runs.<strategy>.<n_runs|ade_mean_runs_m|ade_ci95_low_m|
    ade_ci95_high_m>``."""
    import math

    out = {}
    for r in rows:
        name = str(r.get("sequence", "all")) + (f".s{r['seed']}" if r.get("seed") else "")
        for key in ("ade_m", "fde_m", "nees_mean", "nees_frac_inside", "nis_mean"):
            value = r.get(key)
            if value is not None and math.isfinite(value):
                out[f"{name}.{r['strategy']}.{key}"] = float(value)
        # Repetition summary (the same on every run's row): mean over runs and 95% interval.
        for key in ("n_runs", "ade_mean_runs_m", "ade_ci95_low_m", "ade_ci95_high_m"):
            value = r.get(key)
            if value is not None and math.isfinite(value):
                out[f"runs.{r['strategy']}.{key}"] = float(value)
    return out


def log_evaluation_run(
    catalog,
    params: dict[str, Any],
    rows,
    artifacts=(),
    run_name: str | None = None,
    model_uri: str | None = None,
    cfg: NeucovConfig | None = None,
) -> str:
    """One Kalman evaluation as a run of the "neucov-kalman" experiment: the flat parameters,
    the metrics of :func:`metric_items`, the files given (plots/ and tables/) and, with
    ``cfg``, the covariances table of its data hash as the run's dataset input.
    With ``model_uri`` (the model the "predicted" strategies used) their metrics are also logged
    against that model (MLflow's model-linked metrics: they show on the model's page, beside
    its Table 2 row). Returns the run id."""
    with run(catalog, KALMAN_EXPERIMENT, run_name, system_metrics=False) as active:
        _log_flat_params(params)
        log_metrics(metric_items(rows))
        predicted = [r for r in rows if r.get("strategy") in MODEL_STRATEGIES]
        if model_uri and predicted:
            model_id = mlflow.models.get_model_info(model_uri).model_id
            on_model = {f"kalman.{k}": v for k, v in metric_items(predicted).items()}
            mlflow.log_metrics(on_model, model_id=model_id)
        if cfg is not None:
            log_covariances_input(catalog, cfg, "evaluation")
        log_files(artifacts)
        return active.info.run_id


def log_tuning_run(
    catalog, params: dict[str, Any], tuning, artifacts, key: str, cfg: NeucovConfig | None = None
) -> str:
    """An IMU-noise grid (neucov.evaluation.tuning) as a run of the "neucov-kalman" experiment:
    the parameters, the chosen values, each grid point's mean ADE per strategy as a metric
    (``grid.<gyro>_<accel>.<strategy>.ade_m``), the grid's files (tables/) and, with ``cfg``,
    the covariances table as the run's dataset input. Returns the run id."""
    with run(catalog, KALMAN_EXPERIMENT, f"kalman-noise-{key}", system_metrics=False) as active:
        _log_flat_params(params)
        if cfg is not None:
            log_covariances_input(catalog, cfg, "tuning")
        metrics = {
            "best.gyro_noise_radps": tuning.best.gyro_noise_radps,
            "best.accel_noise_mps2": tuning.best.accel_noise_mps2,
        }
        for p in tuning.points:
            point = f"{p.gyro_noise_radps:g}_{p.accel_noise_mps2:g}"
            for name in tuning.strategies:
                metrics[f"grid.{point}.{name}.ade_m"] = p.mean_ade_m(name)
        log_metrics(metrics)
        log_files(artifacts)
        return active.info.run_id


# -- training and pre-training runs -------------------------------------------------------------


@dataclass(frozen=True)
class TrainingRun:
    """A tracked training run: the learning stage's result and where MLflow holds it."""

    run_id: str
    model_uri: str
    registered_name: str
    version: str | None
    champion: bool
    trained: Any  # neucov.learning.TrainedModel: the model, its history and test metrics


def _log_dataset(catalog, cfg: NeucovConfig, data, dataset: str) -> None:
    """The run's input: the covariances table at the version read (an MLflow dataset whose
    source names the table and version), and the dataset's picture (per-sequence sigma along the
    drive, wrong-minimum fraction) as artifacts and metrics."""
    from neucov.generation.dataset_picture import dataset_picture

    root = catalog.table_uri("covariances")
    log_table_input(
        root, data.table_version, cfg.result_hash(), {s: len(d) for s, d in data.splits.items()}
    )
    mlflow.set_tag("neucov.dataset", dataset)
    with tempfile.TemporaryDirectory() as tmp:
        picture = dataset_picture(root, Path(tmp), cfg.result_hash())
        mlflow.log_artifacts(tmp, "dataset")
    log_metrics(picture.metrics())


def _epoch_metrics(r) -> None:
    from neucov.learning.inference import metrics_dict

    values = {
        "train_loss": r.train_loss,
        "val_loss": r.val_loss,
        "epoch_seconds": r.seconds,
        "samples_per_s": r.samples / r.seconds,
    }
    values.update(metrics_dict(r.train, "train"))
    values.update(metrics_dict(r.val, "val"))
    log_metrics(values, step=r.epoch)


@dataclass(frozen=True)
class CurveRun:
    """A tracked learning curve: its MLflow run, its points, the table and the plot."""

    run_id: str
    points: list
    markdown: str
    plot: Path


def track_learning_curve(
    catalog,
    cfg: NeucovConfig,
    sizes: list[int],
    seeds: list[int],
    dataset: str = "sim",
) -> CurveRun:
    """The learning curve (`neucov.learning.curve.learning_curve`) inside one MLflow run: the
    configuration, one ``curve.*`` metric per point (step = training scans, one series per
    seed), and the table and plot as artifacts (also under the reports folder)."""
    from neucov import learning
    from neucov.learning.curve import curve_markdown, learning_curve, plot_curve

    data = learning.load_data(catalog.store(), lambda seq: catalog.open_sequence(dataset, seq), cfg)
    key = learning.training_key(cfg)
    folder = catalog.path("reports") / "learning_curve" / key
    with run(catalog, EXPERIMENT, f"learning-curve-{key}") as active:
        log_config(
            cfg,
            {
                "neucov.kind": "learning_curve",
                "neucov.variant": learning.variant_name(cfg),
                "neucov.data_hash": cfg.result_hash(),
                "neucov.regime": cfg.perturbation.regime,
                "neucov.curve_sizes": ",".join(str(n) for n in sizes),
                "neucov.curve_seeds": ",".join(str(n) for n in seeds),
            },
        )

        def log_point(point) -> None:
            log.info(
                "learning curve: %d training scans, seed %d: test KL median %.4g (%.0f s)",
                point.n_train, point.seed, point.test_kl_median, point.seconds,
            )  # fmt: skip
            metrics = {
                f"curve.seed{point.seed}.test_kl_median": point.test_kl_median,
                f"curve.seed{point.seed}.test_kl_mean": point.test_kl_mean,
                f"curve.seed{point.seed}.best_val_kl": point.best_val_kl,
            }
            log_metrics(metrics, step=point.n_train)

        log_table_input(
            catalog.table_uri("covariances"), data.table_version, cfg.result_hash(),
            {s: len(d) for s, d in data.splits.items()},
        )  # fmt: skip
        points = learning_curve(
            data, cfg, sizes, catalog.path("checkpoints") / f"curve-{key}", seeds, log_point
        )
        markdown = curve_markdown(points)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "learning_curve.md").write_text(markdown + "\n")
        title = f"learning curve ({key}, KL {cfg.train.kl_direction.replace('_', ' ')})"
        plot = plot_curve(points, folder / "learning_curve.png", title)
        mlflow.log_artifact(str(folder / "learning_curve.md"), "learning_curve")
        mlflow.log_artifact(str(plot), "learning_curve")
        return CurveRun(active.info.run_id, points, markdown, plot)


def track_training(
    catalog,
    cfg: NeucovConfig,
    dataset: str = "sim",
    run_name: str | None = None,
    resume: bool = True,
    register: bool = True,
    trust_model_code: bool = False,
) -> TrainingRun:
    """Train the configured covariance model (`neucov.learning.train_model`) inside an MLflow
    run: parameters, the table version read, epoch metrics, test metrics, plots, the logged
    model, its registration and the per-data `champion` alias when its validation KL is best.

    ``run_name`` names the run and its checkpoint folder (default ``<variant>-<key>``); with
    ``resume`` a checkpoint folder's ``last.pt`` and its MLflow run are continued. The model
    is registered under its variant's name (`registered_name`); ``trust_model_code`` lets an
    MLflow ``train.init_from`` run its own code (`init_state`).
    """
    import json

    from neucov import learning
    from neucov.icp.factory import engine_name

    use_catalog(catalog)  # a models:/ URI of init_from lives in the catalog's tracking store
    state = None
    if cfg.train.init_from:  # first: a model that does not load safely stops the run at once
        state = init_state(cfg.train.init_from, catalog, trust_model_code)
    data = learning.load_data(catalog.store(), lambda seq: catalog.open_sequence(dataset, seq), cfg)
    variant, key = learning.variant_name(cfg), learning.training_key(cfg)
    run_name = run_name or f"{variant}-{key}"
    checkpoint_dir = catalog.path("checkpoints") / run_name
    previous_run = learning.previous_run_id(checkpoint_dir) if resume else None
    entry = catalog.entry("covariance_model")
    name, alias = registered_name(catalog, model_variant(cfg)), str(entry.get("alias", "champion"))
    with run(catalog, EXPERIMENT, run_name, previous_run) as active:
        run_id = active.info.run_id
        if previous_run is None:
            log_config(
                cfg,
                {
                    "neucov.variant": variant,
                    "neucov.data_hash": cfg.result_hash(),
                    "neucov.regime": cfg.perturbation.regime,
                    "neucov.engine": engine_name(cfg.icp),
                    "neucov.training_key": key,
                    "neucov.kl_direction": cfg.train.kl_direction,
                },
            )
            _log_dataset(catalog, cfg, data, dataset)
            skipped = {f"skipped_{s}": float(r.total) for s, r in data.skipped.items()}
            sizes = {f"n_{s}": float(len(d)) for s, d in data.splits.items()}
            log_metrics({**skipped, **sizes})
        trained = learning.train_model(
            data,
            cfg,
            checkpoint_dir,
            resume=resume,
            init_state=state,
            on_epoch=_epoch_metrics,
            checkpoint_extra={"mlflow_run_id": run_id},
        )
        warm = trained.warm_start
        if previous_run is None:  # what the run started with (the library found it out)
            mlflow.set_tag("neucov.device", trained.device)
            log_metrics({"sampling_ess": trained.sampling_ess})
            if warm:
                mlflow.log_text(json.dumps(warm.__dict__, indent=1), "init_from.json")
                log_metrics(
                    {"init_loaded_keys": len(warm.loaded), "init_missing_keys": len(warm.missing)}
                )
        log_metrics(
            {
                BEST_METRIC: trained.best_val_kl,
                "best_epoch": trained.best_epoch,
                **learning.metrics_dict(trained.test, "test"),
            }
        )
        log_training_outcome(trained)
        with tempfile.TemporaryDirectory() as tmp:
            for path in learning.training_plots(trained, data, Path(tmp), cfg.train.n_plot_scans):
                mlflow.log_artifact(str(path), "plots")
        logged = log_covariance_model(
            trained.model, trained.preparer, name if register else None,
            settings=model_settings(cfg),
        )  # fmt: skip
        mlflow.set_tag("neucov.model_uri", logged.model_uri)
        champion = False
        if register and logged.version is not None:
            tag_version(
                name,
                logged.version,
                {
                    "neucov.data_hash": cfg.result_hash(),
                    "neucov.config_hash": config_hash(cfg),
                    "neucov.variant": variant,
                    "neucov.dataset": dataset,
                    "neucov.engine": engine_name(cfg.icp),
                    "neucov.regime": learning.start_sigmas(cfg),
                    "neucov.best_val_kl": f"{trained.best_val_kl:.6g}",
                },
            )
            champion = promote_if_better(
                name,
                alias,
                logged.version,
                trained.best_val_kl,
                model_data_key(cfg),
                improved_over_init=trained.improved_over_init,
            )
    return TrainingRun(
        run_id, logged.model_uri, name if register else "", logged.version, champion, trained
    )


def log_training_outcome(trained) -> None:
    """Beside the best epoch: the validation numbers as initialised (``initial_val_kl``,
    ``initial_val_score``), the tag ``improved_over_init``, and the calibration scales
    (params ``calibration_scale``, ``calibration_scale_initial``; metric
    ``val_mean_nees_uncalibrated``)."""
    values = {
        "initial_val_kl": trained.initial_val_kl,
        "initial_val_score": trained.initial_val_score,
        "best_val_score": trained.best_val_score,
        "val_mean_nees_uncalibrated": trained.calibration.mean_nees_before,
    }
    log_metrics({k: v for k, v in values.items() if np.isfinite(v)})
    mlflow.set_tag("improved_over_init", str(bool(trained.improved_over_init)).lower())
    params = {
        "calibration_scale": f"{trained.calibration.scale:.6g}",
        "calibration_scale_initial": f"{trained.initial_calibration.scale:.6g}",
        "calibration_block": trained.calibration.block,
        "calibration_source": trained.calibration.source[:250],
    }
    try:
        mlflow.log_params(params)
    except mlflow.exceptions.MlflowException:  # a resumed run that calibrated anew
        mlflow.set_tags({f"resumed.{k}": v for k, v in params.items()})


@dataclass(frozen=True)
class PretrainRun:
    run_id: str
    model_uri: str
    weights_path: Path
    history: list[dict[str, float]]
    n_train: int
    n_val: int


def track_pretraining(catalog, cfg: NeucovConfig, dataset: str = "sim") -> PretrainRun:
    """Segmentation pre-training (`neucov.learning.pretrain_segmentation`) in an MLflow run of
    the "neucov-pretrain" experiment; the backbone goes to the checkpoints folder and is logged
    as a model whose URI `train.init_from` accepts."""
    from neucov import learning
    from neucov.learning.checkpoint import save_weights

    with run(catalog, PRETRAIN_EXPERIMENT, f"pretrain-{cfg.model.size}") as r:
        log_config(cfg, {"neucov.variant": "pretrain", "neucov.dataset": dataset})
        # The covariances table names the held-out frames whose map windows pre-training skips.
        log_covariances_input(catalog, cfg, "pretraining")
        result = learning.pretrain_segmentation(
            catalog.store(),
            lambda seq: catalog.open_sequence(dataset, seq),
            catalog.sequences(dataset),
            cfg,
            on_epoch=lambda epoch, record: log_metrics(record, step=epoch),
        )
        preparer = learning.preparer_for(cfg)
        folder = catalog.path("checkpoints") / f"pretrain-{r.info.run_id}"
        folder.mkdir(parents=True, exist_ok=True)
        weights = save_weights(result.model, preparer, folder / "weights.pt")
        logged = log_covariance_model(
            result.model, preparer, None, name="backbone", settings=model_settings(cfg)
        )
    return PretrainRun(
        r.info.run_id, logged.model_uri, weights, result.history, result.n_train, result.n_val
    )
