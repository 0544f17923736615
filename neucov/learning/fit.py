"""`train_covariance_model`: covariance table + scans -> trained model, tracked and registered.

Reads like its stages: load the splits -> build the model (optionally from pre-trained
backbone weights) -> fit with checkpoints -> test metrics -> plots -> log and register the
model -> move the `champion` alias when the validation KL is the best so far.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neucov.config import NeucovConfig, stable_hash
from neucov.flows import tracking
from neucov.learning.data import ScanPreparer, TrainingData, load_training_data
from neucov.learning.inference import choose_device, metrics_dict
from neucov.learning.loop import EpochRecord, evaluate_split, fit
from neucov.learning.loss import CovarianceMetrics
from neucov.learning.model import build_model
from neucov.learning.prediction_plots import plot_scan_ellipses, plot_variances
from neucov.learning.warmstart import WarmStart, load_backbone

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainingRun:
    """What a training run produced (the model itself is in MLflow and in the checkpoints)."""

    run_id: str
    variant: str
    model_uri: str
    registered_name: str
    version: str | None
    champion: bool
    best_epoch: int
    best_val_kl: float
    test: CovarianceMetrics
    history: list[EpochRecord]
    skipped: dict[str, int]
    checkpoint_dir: Path
    warm_start: WarmStart | None


def preparer_for(cfg: NeucovConfig) -> ScanPreparer:
    """The scan reduction the configured model expects (fixed size for PointNet++)."""
    n_points = cfg.model.n_points if cfg.model.backbone == "pointnet2" else None
    return ScanPreparer(cfg.model.scan_voxel_m, n_points)


def variant_name(cfg: NeucovConfig) -> str:
    """pointnet2, cylinder3d or cylinder3d-pretrained (the rows of the paper's Table 2)."""
    return cfg.model.backbone + ("-pretrained" if cfg.train.init_from else "")


def training_key(cfg: NeucovConfig) -> str:
    """Hash of what a checkpoint may be resumed under: data, model and training settings
    except those that only stop or observe the run (epochs, threads, device, plots)."""
    train = cfg.train.model_dump(
        mode="json", exclude={"epochs", "num_threads", "device", "n_plot_scans"}
    )
    return stable_hash(
        {
            "data": cfg.result_hash(),
            "engine": cfg.icp.engine,
            "model": cfg.model.model_dump(mode="json"),
            "train": train,
        }
    )


def load_data(catalog, cfg: NeucovConfig, dataset: str) -> TrainingData:
    """Splits of the covariances table made with this configuration's hash and engine."""
    return load_training_data(
        catalog.table_uri("covariances"),
        lambda seq: catalog.open_sequence(dataset, seq),
        preparer_for(cfg),
        cfg.result_hash(),
        cfg.icp.engine,
        table_version=cfg.train.table_version,
    )


def _log_dataset(catalog, cfg: NeucovConfig, data: TrainingData, dataset: str) -> None:
    """The run's input: the covariances table at the version read (an MLflow dataset whose
    source names the table and version), and the dataset's picture (per-sequence sigma along the
    drive, wrong-minimum fraction) as artifacts and metrics."""
    import mlflow

    from neucov.generation.dataset_picture import dataset_picture

    root = catalog.table_uri("covariances")
    tracking.log_table_input(
        root, data.table_version, cfg.result_hash(), {s: len(d) for s, d in data.splits.items()}
    )
    mlflow.set_tag("neucov.dataset", dataset)
    with tempfile.TemporaryDirectory() as tmp:
        picture = dataset_picture(root, Path(tmp), cfg.result_hash())
        mlflow.log_artifacts(tmp, "dataset")
    tracking.log_metrics(picture.metrics())


def _log_plots(model, data: TrainingData, preparer: ScanPreparer, Y_test, cfg) -> None:
    import mlflow

    with tempfile.TemporaryDirectory() as tmp:
        test = data["test"]
        mlflow.log_artifact(
            str(plot_variances(Y_test, test.Y, Path(tmp) / "variance_test.png", "test split")),
            "plots",
        )
        val = data["val"]
        n = min(cfg.train.n_plot_scans, len(val))
        if n:
            from neucov.learning.inference import predict_covariances

            scans = [val.scan(i) for i in range(n)]
            Y_hat = predict_covariances(model, [preparer.finish(*s) for s in scans])
            labels = [f"{t.sequence}:{t.frame}" for t in val.targets[:n]]
            path = plot_scan_ellipses(
                [p for p, _ in scans], Y_hat, val.Y[:n], labels, Path(tmp) / "ellipses_val.png"
            )
            mlflow.log_artifact(str(path), "plots")


def train_covariance_model(
    catalog,
    cfg: NeucovConfig,
    dataset: str = "sim",
    run_name: str | None = None,
    resume: bool = True,
    register: bool = True,
) -> TrainingRun:
    """Train the configured covariance model on the catalog's covariances table.

    Parameters
    ----------
    catalog : `neucov.flows.catalog.Catalog` (tables, scans, checkpoints, tracking, model name).
    cfg : configuration; ``model`` and ``train`` sections choose the network and the loop,
        the covariance rows used are those of ``cfg.result_hash()`` and ``cfg.icp.engine``.
    dataset : catalog dataset the scans are read from.
    run_name : MLflow run name and checkpoint folder; by default ``<variant>-<key>``.
    resume : go on from the checkpoint folder's ``last.pt`` (and its MLflow run) if present.
    register : register the model under the catalog's ``covariance_model`` name and move its
        alias when this run's validation KL is the best.
    """
    from neucov.learning import checkpoint as ckpt

    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    device = choose_device(cfg.train.device)
    preparer = preparer_for(cfg)
    data = load_data(catalog, cfg, dataset)
    variant = variant_name(cfg)
    key = training_key(cfg)
    run_name = run_name or f"{variant}-{key}"
    checkpoint_dir = catalog.path("checkpoints") / run_name
    last = checkpoint_dir / ckpt.LAST
    previous_run = None
    if resume and last.is_file():
        previous_run = ckpt.load_checkpoint(last).get("mlflow_run_id")
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg.model)
    warm = load_backbone(model, cfg.train.init_from) if cfg.train.init_from else None
    if warm:
        log.info(
            "init_from %s: %d backbone tensors loaded, %d missing, %d unexpected",
            warm.source,
            len(warm.loaded),
            len(warm.missing),
            len(warm.unexpected),
        )
    model.to(device)
    entry = catalog.entry("covariance_model")
    name, alias = str(entry.get("name")), str(entry.get("alias", "champion"))
    with tracking.run(catalog, tracking.EXPERIMENT, run_name, previous_run) as active:
        run_id = active.info.run_id
        if previous_run is None:
            tracking.log_config(
                cfg,
                {
                    "neucov.variant": variant,
                    "neucov.data_hash": cfg.result_hash(),
                    "neucov.generation.regime": cfg.perturbation.regime,
                    "neucov.engine": cfg.icp.engine,
                    "neucov.training_key": key,
                    "neucov.device": str(device),
                },
            )
            _log_dataset(catalog, cfg, data, dataset)
            skipped = {f"skipped_{s}": float(r.total) for s, r in data.skipped.items()}
            sizes = {f"n_{s}": float(len(d)) for s, d in data.splits.items()}
            ess = sampling_ess(cfg, data["train"].Y)
            log.info(
                "sampling %s: effective sample size %.1f of %d training scans",
                cfg.train.sampling,
                ess,
                len(data["train"]),
            )
            tracking.log_metrics({**skipped, **sizes, "sampling_ess": ess})
            if warm:
                import json

                import mlflow

                mlflow.log_text(json.dumps(warm.__dict__, indent=1), "init_from.json")
                tracking.log_metrics(
                    {"init_loaded_keys": len(warm.loaded), "init_missing_keys": len(warm.missing)}
                )

        def on_epoch(r: EpochRecord) -> None:
            values = {
                "train_loss": r.train_loss,
                "val_loss": r.val_loss,
                "epoch_seconds": r.seconds,
                "samples_per_s": r.samples / r.seconds,
            }
            values.update(metrics_dict(r.train, "train"))
            values.update(metrics_dict(r.val, "val"))
            tracking.log_metrics(values, step=r.epoch)

        result = fit(
            model,
            data["train"],
            data["val"],
            preparer,
            cfg.train,
            checkpoint_dir,
            resume=resume,
            on_epoch=on_epoch,
            checkpoint_extra={"config": cfg.model_dump(mode="json"), "mlflow_run_id": run_id},
        )
        settings = cfg.train
        _, test_metrics, Y_test = evaluate_split(result.model, data["test"], preparer, settings)
        tracking.log_metrics(
            {
                tracking.BEST_METRIC: result.best_val_kl,
                "best_epoch": result.best_epoch,
                **metrics_dict(test_metrics, "test"),
            }
        )
        _log_plots(result.model, data, preparer, Y_test, cfg)
        logged = tracking.log_covariance_model(
            result.model.cpu(), preparer, name if register else None
        )
        import mlflow

        mlflow.set_tag("neucov.model_uri", logged.model_uri)
        champion = False
        if register and logged.version is not None:
            tracking.tag_version(
                name,
                logged.version,
                {
                    "neucov.data_hash": cfg.result_hash(),
                    "neucov.config_hash": tracking.config_hash(cfg),
                    "neucov.variant": variant,
                    "neucov.dataset": dataset,
                    "neucov.engine": cfg.icp.engine,
                    "neucov.generation.regime": _regime(cfg),
                    "neucov.best_val_kl": f"{result.best_val_kl:.6g}",
                },
            )
            champion = tracking.promote_if_better(
                name, alias, logged.version, result.best_val_kl, cfg.result_hash()
            )
    return TrainingRun(
        run_id=run_id,
        variant=variant,
        model_uri=logged.model_uri,
        registered_name=name if register else "",
        version=logged.version,
        champion=champion,
        best_epoch=result.best_epoch,
        best_val_kl=result.best_val_kl,
        test=test_metrics,
        history=result.history,
        skipped={s: r.total for s, r in data.skipped.items()},
        checkpoint_dir=checkpoint_dir,
        warm_start=warm,
    )


def _regime(cfg: NeucovConfig) -> str:
    """The start distribution the covariances describe, as its sigmas (m, deg): it decides
    what a model learnt (DESIGN.md, start-distribution regimes)."""
    p = cfg.perturbation
    return (
        "sigma_m="
        + ",".join(f"{v:g}" for v in p.sigma_m)
        + ";sigma_deg="
        + ",".join(f"{v:g}" for v in p.sigma_deg)
    )


def sampling_ess(cfg: NeucovConfig, Y_train: np.ndarray) -> float:
    """Kish's effective sample size of the configured sampling law over the training targets."""
    from neucov.learning.trainset import effective_sample_size

    return effective_sample_size(cfg.train.sampling_spec.weights(Y_train))


def mean_covariance(Y_train: np.ndarray) -> np.ndarray:
    """(6, 6) the training set's mean covariance (the baseline any model must beat)."""
    return np.asarray(Y_train, dtype=np.float64).mean(axis=0)
