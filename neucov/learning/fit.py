"""`train_model`: training data + settings -> a trained covariance model (a frozen result).

Reads like its stages: build the model (optionally from pre-trained backbone weights) -> fit
with checkpoints -> test metrics. Nothing here tracks or registers: the edge
(`neucov.flows.tracking.track_training`) opens the MLflow run, passes an ``on_epoch`` observer
and logs the result.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from neucov.config import NeucovConfig, stable_hash
from neucov.errors import DataError
from neucov.icp.factory import engine_name
from neucov.learning import checkpoint as ckpt
from neucov.learning.calibration import Calibration, fit_calibration
from neucov.learning.data import ScanPreparer, SplitData, TrainingData, load_training_data
from neucov.learning.inference import choose_device, predict_covariances
from neucov.learning.loop import EpochRecord, evaluate_split, fit
from neucov.learning.loss import CovarianceMetrics
from neucov.learning.model import CovarianceNet, build_model
from neucov.learning.prediction_plots import plot_scan_ellipses, plot_variances
from neucov.learning.warmstart import WarmStart, load_backbone
from neucov.models.backbones import backbone
from neucov.store import CovarianceStore, icp_closed_form

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainedModel:
    """What a training run produced: the best trained model (on the CPU), its scan preparation
    and its numbers. ``Y_test`` are its predictions of the test split, in the split's order.
    ``best_epoch`` is a trained epoch (0-based), never the initialisation, whose validation
    numbers are ``initial_val`` / ``initial_val_kl`` (mean KL) / ``initial_val_score`` (the
    early-stopping score); ``improved_over_init`` False says no trained epoch beat it.
    ``calibration`` (and ``initial_calibration``, the model as initialised) is the scale fitted
    on the validation drives' ICP errors (neucov.learning.calibration); the model carries both
    and its initial weights (``model.calibration``, ``model.initial_state``) into its weights
    file."""

    model: CovarianceNet
    preparer: ScanPreparer
    variant: str
    training_key: str
    best_epoch: int
    best_val_kl: float
    test: CovarianceMetrics
    Y_test: np.ndarray
    history: list[EpochRecord]
    skipped: dict[str, int]
    sampling_ess: float
    checkpoint_dir: Path
    warm_start: WarmStart | None
    device: str
    initial_val: CovarianceMetrics | None = None
    initial_val_kl: float = float("nan")
    initial_val_score: float = float("nan")
    best_val_score: float = float("nan")
    improved_over_init: bool = True
    calibration: Calibration = Calibration()
    initial_calibration: Calibration = Calibration()


def preparer_for(cfg: NeucovConfig) -> ScanPreparer:
    """The scan reduction the configured model expects (fixed size for PointNet++)."""
    n_points = cfg.model.n_points if backbone(cfg.model.backbone).fixed_points else None
    return ScanPreparer(cfg.model.scan_voxel_m, n_points)


def variant_name(cfg: NeucovConfig) -> str:
    """pointnet2, cylinder3d or cylinder3d-pretrained (the rows of the paper's Table 2), with
    "-hybrid" after the backbone for the Hessian's correction (cylinder3d-hybrid, ...) or
    "-regrid" for the shifted grids', and "-map" after that for a map-aware model
    (cylinder3d-map, cylinder3d-hybrid-map, ...)."""
    hybrid = {"none": "", "hessian": "-hybrid"}.get(
        cfg.model.closed_form_input, f"-{cfg.model.closed_form_input}"
    )
    hybrid += "-map" if cfg.model.map_features else ""
    return cfg.model.backbone + hybrid + ("-pretrained" if cfg.train.init_from else "")


def training_key(cfg: NeucovConfig) -> str:
    """Hash of what a checkpoint may be resumed under: data, model and training settings
    except those that only stop or observe the run (epochs, threads, device, plots)."""
    exclude = {"epochs", "num_threads", "device", "n_plot_scans", "compare_closed_form_inputs"}
    if cfg.train.target == "all_draws":  # runs made before the field existed: their key stays
        exclude.add("target")
    train = cfg.train.model_dump(mode="json", exclude=exclude)
    return stable_hash(
        {
            "data": cfg.result_hash(),
            "engine": engine_name(cfg.icp),
            # Runs made before map_features existed were scan-only: their key stays.
            "model": cfg.model.model_dump(
                mode="json", exclude=None if cfg.model.map_features else {"map_features"}
            ),
            "train": train,
        }
    )


def load_data(
    store: CovarianceStore,
    reader_for: Callable[[str], object],
    cfg: NeucovConfig,
) -> TrainingData:
    """Splits of the covariance store made with this configuration's hash and engine, at the
    configured table version (``train.table_version``, None: the newest)."""
    if cfg.train.table_version is not None:
        store = store.at_version(cfg.train.table_version)
    data = load_training_data(
        store,
        reader_for,
        preparer_for(cfg),
        cfg.result_hash(),
        engine_name(cfg.icp),
        closed_form=closed_form_column(cfg),
        map_store=map_store_for(store, reader_for, cfg) if cfg.model.map_features else None,
    )
    if cfg.train.target == "filter_draw":
        data = filter_draw_targets(store, cfg, data)
    if "val" not in data.splits:
        return data
    errors = validation_icp_errors(store, cfg, data["val"].targets)
    return dataclasses.replace(data, val_icp_errors=errors)


def filter_draw_targets(store: CovarianceStore, cfg: NeucovConfig, data: TrainingData):
    """``train.target`` "filter_draw": each training and validation target becomes the scan's
    uncentred Monte Carlo covariance over its trials on the filter's own map (draw 0); a scan
    with fewer than two such trials is left out and counted (``missing_icp_result``). The test
    split keeps the table's Y, which Table 2 scores against.

    Raises DataError when the store has no trials of this configuration."""
    splits = dict(data.splits)
    for name in ("train", "val"):
        if name not in splits:
            continue
        split = splits[name]
        errors = validation_icp_errors(store, cfg, split.targets)
        if errors is None:
            raise DataError(
                f"train.target filter_draw needs the trials table's rows of config hash "
                f"{cfg.result_hash()} (generation.store_trials)",
                path=store.uri("trials") if "trials" in store.tables else None,
            )
        kept = []
        for target, xi in zip(split.targets, errors, strict=True):
            if len(xi) < 2:
                data.skipped[name].missing_icp_result.append((target.sequence, target.frame))
                continue
            Y = xi.T @ xi / (len(xi) - 1)
            kept.append(dataclasses.replace(target, Y=0.5 * (Y + Y.T)))
        splits[name] = SplitData(name, kept, split.store, split.closed_form, split.map_store)
    return dataclasses.replace(data, splits=splits)


def validation_icp_errors(
    store: CovarianceStore, cfg: NeucovConfig, targets
) -> tuple[np.ndarray, ...] | None:
    """Per target (sequence, frame) the errors of its trials on the filter's own map (draw 0 of
    ``local_map.map_draws``, neucov.draws), (n_k, 6) [u; omega]; None when the store has no
    trials of this configuration (generation.store_trials off)."""
    from neucov.draws import FILTER_DRAW, load_trial_errors, map_draw

    if "trials" not in store.tables or not targets:
        return None
    sequences = sorted({t.sequence for t in targets})
    errors = load_trial_errors(store, cfg.result_hash(), engine_name(cfg.icp), sequences)
    if not len(errors):
        return None
    own = errors.select(map_draw(errors.trial, cfg.local_map.map_draws) == FILTER_DRAW)
    by_scan: dict[tuple[str, int], list[np.ndarray]] = {}
    for seq, frame, xi in zip(own.sequence, own.frame, own.xi_err, strict=True):
        by_scan.setdefault((str(seq), int(frame)), []).append(xi)
    return tuple(
        np.array(by_scan.get((t.sequence, int(t.frame)), []), dtype=np.float64).reshape(-1, 6)
        for t in targets
    )


def map_store_for(store: CovarianceStore, reader_for, cfg: NeucovConfig):
    """A map-aware model's map features: generation's draw-0 maps at trial 0's ICP results."""
    from neucov.learning.trainset import MapFeatureStore, icp_result_poses

    T_icp = icp_result_poses(store, cfg.result_hash(), engine_name(cfg.icp))
    return MapFeatureStore(reader_for, cfg.local_map, cfg.seed, cfg.icp.max_correspondence_m, T_icp)


def closed_form_column(cfg: NeucovConfig) -> str | None:
    """The covariance-row column a hybrid model takes (`neucov.store.icp_closed_form`); None
    for scan-only."""
    method = cfg.model.closed_form_input
    return icp_closed_form(None if method == "none" else method)


def previous_run_id(checkpoint_dir: Path) -> str | None:
    """The tracking run id a resumable checkpoint folder was written under, if any."""
    last = Path(checkpoint_dir) / ckpt.LAST
    if not last.is_file():
        return None
    return ckpt.load_checkpoint(last).get("mlflow_run_id")


def train_model(
    data: TrainingData,
    cfg: NeucovConfig,
    checkpoint_dir: Path,
    *,
    resume: bool = True,
    init_state: dict[str, torch.Tensor] | None = None,
    on_epoch: Callable[[EpochRecord], None] | None = None,
    checkpoint_extra: dict[str, Any] | None = None,
) -> TrainedModel:
    """Train the configured covariance model on ``data``.

    Parameters
    ----------
    data : the splits (`load_data`).
    cfg : the run spec; ``model`` and ``train`` choose the network and the loop.
    checkpoint_dir : where ``last.pt`` / ``best.pt`` go; with ``resume`` a ``last.pt`` there
        is continued.
    init_state : backbone weights to start from (``train.init_from`` resolved by the caller).
    on_epoch : called with every finished epoch's record (the edge logs it).
    checkpoint_extra : stored in every checkpoint (e.g. the tracking run id).
    """
    if cfg.train.num_threads:
        torch.set_num_threads(cfg.train.num_threads)
    device = choose_device(cfg.train.device)
    preparer = preparer_for(cfg)
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg.model)
    warm = None
    if init_state is not None:
        warm = load_backbone(model, init_state, str(cfg.train.init_from))
        log.info(
            "init_from %s: %d backbone tensors loaded, %d missing, %d unexpected",
            warm.source,
            len(warm.loaded),
            len(warm.missing),
            len(warm.unexpected),
        )
    model.to(device)
    ess = sampling_ess(cfg, data["train"].Y)
    log.info(
        "sampling %s: effective sample size %.1f of %d training scans",
        cfg.train.sampling,
        ess,
        len(data["train"]),
    )
    settings = cfg.train
    result = fit(
        model,
        data["train"],
        data["val"],
        preparer,
        settings,
        checkpoint_dir,
        resume=resume,
        on_epoch=on_epoch,
        checkpoint_extra={"config": cfg.model_dump(mode="json"), **(checkpoint_extra or {})},
        hybrid_base=cfg.model.hybrid_base,
    )
    _, test_metrics, Y_test = evaluate_split(result.model, data["test"], preparer, settings)
    calibration, initial_calibration = calibrate(result, data, preparer, settings)
    model = result.model
    model.calibration = {
        "trained": calibration.as_dict(),
        "initial": initial_calibration.as_dict(),
    }
    model.initial_state = result.initial_state
    kl_dir = settings.kl_direction
    return TrainedModel(
        model=result.model.cpu(),
        preparer=preparer,
        variant=variant_name(cfg),
        training_key=training_key(cfg),
        best_epoch=result.best_epoch,
        best_val_kl=result.best_val_kl,
        test=test_metrics,
        Y_test=Y_test,
        history=result.history,
        skipped={s: r.total for s, r in data.skipped.items()},
        sampling_ess=ess,
        checkpoint_dir=Path(checkpoint_dir),
        warm_start=warm,
        device=str(device),
        initial_val=result.initial_val,
        initial_val_kl=(
            float("nan") if result.initial_val is None else result.initial_val.mean_kl(kl_dir)
        ),
        initial_val_score=result.initial_val_score,
        best_val_score=result.best_val_score,
        improved_over_init=result.improved_over_init,
        calibration=calibration,
        initial_calibration=initial_calibration,
    )


def calibrate(
    result, data: TrainingData, preparer: ScanPreparer, settings
) -> tuple[Calibration, Calibration]:
    """The calibration of the trained model and of the model as initialised on the validation
    drives' ICP errors (`data.val_icp_errors`); uncalibrated (scale 1, with the reason) when
    there are none."""
    import copy

    errors = data.val_icp_errors
    val = data["val"] if "val" in data.splits else None
    if errors is None or val is None or not len(val) or not any(len(e) for e in errors):
        none = Calibration(source="not calibrated: no validation trials on the filter's map")
        log.warning("%s", none.source)
        return none, none
    source = "validation ICP errors on the filter's map (draw 0 trials)"

    def fitted(Y: np.ndarray) -> Calibration:
        # A model whose covariances collapsed below float64's resolution cannot be calibrated;
        # it is still a trained model, scored as it predicts (Table 2 counts what is invalid).
        try:
            return fit_calibration(Y, errors, source)
        except DataError as exc:
            log.warning("not calibrated: %s", exc)
            return Calibration(source=f"not calibrated: {exc}")

    _, _, Y_val = evaluate_split(result.model, val, preparer, settings)
    trained = fitted(Y_val)
    initial = Calibration(source="not calibrated: no initial state")
    if result.initial_state is not None:
        start = copy.deepcopy(result.model)
        start.load_state_dict(result.initial_state)
        _, _, Y_init = evaluate_split(start, val, preparer, settings)
        initial = fitted(Y_init)
    log.info(
        "calibration on %d validation scans (%d ICP errors): scale %.4g (mean NEES %.3g -> 6); "
        "as initialised: scale %.4g (mean NEES %.3g)",
        trained.n_scans,
        trained.n_errors,
        trained.scale,
        trained.mean_nees_before,
        initial.scale,
        initial.mean_nees_before,
    )
    return trained, initial


def training_plots(
    trained: TrainedModel, data: TrainingData, folder: Path, n_plot_scans: int
) -> list[Path]:
    """The figures of a training run, written into ``folder``: predicted against target
    variances of the test split, and the first validation scans with their ellipses."""
    test, val = data["test"], data["val"]
    paths = [plot_variances(trained.Y_test, test.Y, folder / "variance_test.png", "test split")]
    n = min(n_plot_scans, len(val))
    if n:
        scans = [val.scan(i) for i in range(n)]
        Y_hat = predict_covariances(
            trained.model,
            [trained.preparer.finish(*s) for s in scans],
            closed_forms=None if val.C is None else val.C[:n],
        )
        labels = [f"{t.sequence}:{t.frame}" for t in val.targets[:n]]
        paths.append(
            plot_scan_ellipses(
                [p for p, _ in scans], Y_hat, val.Y[:n], labels, folder / "ellipses_val.png"
            )
        )
    return paths


def start_sigmas(cfg: NeucovConfig) -> str:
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
