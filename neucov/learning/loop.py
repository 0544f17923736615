"""The training loop: Adam on alpha KL + beta Huber, validation KL every epoch, checkpoints,
resume and early stopping. Takes the ``train`` section (`TrainConfig`), whose properties give
the augmentation and the sampling law.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from neucov.learning import checkpoint as ckpt
from neucov.learning.data import ScanPreparer, SplitData
from neucov.learning.inference import metrics_of, model_device, predict_cholesky
from neucov.learning.loss import (
    CovarianceMetrics,
    covariance_loss,
    fit_closed_form_scale,
    fit_mean_blend,
    fit_mean_sum,
)
from neucov.learning.progress import StepProgress, eta_s
from neucov.learning.train_config import TrainConfig
from neucov.models import covariance_from_cholesky, fit_axis_scale

log = logging.getLogger(__name__)

#: The model as initialised (fitted scale and base, untrained weights), beside last.pt/best.pt.
INIT = "init.pt"


@dataclass(frozen=True)
class EpochRecord:
    """One finished epoch: train and validation loss and metrics."""

    epoch: int
    train_loss: float
    train: CovarianceMetrics
    val_loss: float
    val: CovarianceMetrics
    seconds: float
    samples: int


@dataclass(frozen=True)
class FitResult:
    """The model holds the best trained epoch's weights: the lowest validation score (the mean
    or the median KL, TrainConfig.early_stopping, in TrainConfig.kl_direction) among the epochs
    that ran; ``best_val_kl`` is that epoch's mean KL in the same direction. The model as
    initialised is never a candidate: its validation metrics are ``initial_val`` and its score
    ``initial_val_score``, and ``improved_over_init`` says whether the best epoch beat it (a run
    whose training only made the model worse says so instead of handing back its start).
    ``initial_state`` is the state dict as initialised (fitted scale and base included)."""

    model: torch.nn.Module
    history: list[EpochRecord]
    best_epoch: int
    best_val_kl: float
    stopped_early: bool
    resumed_from_epoch: int
    checkpoint_dir: Path
    extra: dict[str, Any] = field(default_factory=dict)
    initial_val: CovarianceMetrics | None = None
    initial_val_score: float = float("nan")
    best_val_score: float = float("nan")
    improved_over_init: bool = True
    initial_state: dict[str, torch.Tensor] | None = None


def _loss(model, batch, s: TrainConfig):
    L = model(batch.scans, batch.closed_form)
    return L, covariance_loss(L, batch.Y, s.alpha, s.beta, s.huber_delta, s.kl_direction)


def evaluate_split(
    model: torch.nn.Module, data: SplitData, preparer: ScanPreparer, s: TrainConfig
) -> tuple[float, CovarianceMetrics, np.ndarray]:
    """Loss, metrics and (B, 6, 6) predictions of a whole split, unaugmented."""
    scans = [preparer.finish(*data.scan(i)) for i in range(len(data))]
    L = predict_cholesky(model, scans, s.batch_size, data.C)
    Y = torch.as_tensor(data.Y)
    loss = float(covariance_loss(L, Y, s.alpha, s.beta, s.huber_delta, s.kl_direction).total)
    Y_hat = covariance_from_cholesky(L).numpy()
    return loss, metrics_of(Y_hat, data.Y), Y_hat


def fit(
    model: torch.nn.Module,
    train: SplitData,
    val: SplitData,
    preparer: ScanPreparer,
    s: TrainConfig,
    checkpoint_dir: Path,
    resume: bool = False,
    on_epoch: Callable[[EpochRecord], None] | None = None,
    checkpoint_extra: dict[str, Any] | None = None,
    hybrid_base: str = "mean_blend",
) -> FitResult:
    """Train ``model`` (a CovarianceNet already on its device) and return the best weights.

    Before the first epoch the head's per-axis scale is fitted on the training targets
    (`fit_axis_scale`) and a hybrid head's base (``hybrid_base``, `ModelConfig`); they are
    buffers, saved with the weights. The model as initialised is scored on validation too and
    kept (``init.pt``, FitResult.initial_state), but the best epoch is chosen among the trained
    epochs only; when none beats the initialisation the run logs a warning and
    FitResult.improved_over_init is False. With ``resume`` and a ``last.pt`` in
    ``checkpoint_dir`` the run goes on after its last finished epoch. ``checkpoint_extra`` is
    stored in every checkpoint (configuration, MLflow run id).
    """
    checkpoint_dir = Path(checkpoint_dir)
    device = model_device(model)
    optimiser = torch.optim.Adam(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    history: list[EpochRecord] = []
    initial_val: CovarianceMetrics | None = None
    init_score = float("nan")
    initial_state: dict[str, torch.Tensor] | None = None
    # best_score decides (the early_stopping criterion); best_kl is that epoch's mean KL, the
    # number every run reports, so runs stopped on different criteria stay comparable.
    start, best_score, best_kl, best_epoch, bad = 0, float("inf"), float("inf"), -1, 0
    last = checkpoint_dir / ckpt.LAST
    init_path = checkpoint_dir / INIT
    if resume and last.is_file():
        state = ckpt.load_checkpoint(last)
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        ckpt.restore_rng_states(state["rng"])
        start, best_kl, best_epoch, bad = (
            state["epoch"] + 1,
            state["best_val_kl"],
            state["best_epoch"],
            state["bad_epochs"],
        )
        best_score = state.get("best_val_score", best_kl)
        if state.get("initial_val") is not None:
            initial_val = CovarianceMetrics(**state["initial_val"])
            init_score = float(state.get("initial_val_score", float("nan")))
        if init_path.is_file():
            initial_state = ckpt.load_checkpoint(init_path)["model"]
        history = [_record_from_dict(h) for h in state["history"]]
        log.info("resumed from %s after epoch %d", last, state["epoch"])
    else:
        model.head.set_axis_scale(fit_axis_scale(torch.as_tensor(train.Y)))
        if train.C is not None and hasattr(model.head, "set_correction_scale"):
            scale = fit_closed_form_scale(train.Y, train.C, s.kl_direction)
            if hybrid_base == "mean_sum":
                scale, weight, mean = fit_mean_sum(
                    train.Y, train.C, model.head.axis_scale, s.kl_direction
                )
                model.head.set_mean_sum(scale, weight, mean)
                log.info(
                    "hybrid head starts at %.4g x the closed form + %.2f x the mean covariance "
                    "(fitted on train)",
                    scale,
                    weight,
                )
            elif hybrid_base == "mean_blend":
                weight, mean = fit_mean_blend(
                    train.Y, train.C, scale, model.head.axis_scale, s.kl_direction
                )
                model.head.set_mean_blend(scale, weight, mean)
                log.info(
                    "hybrid head starts at the blend of %.4g x the closed form with the mean "
                    "covariance, weight %.2f (fitted on train)",
                    scale,
                    weight,
                )
            else:
                model.head.set_correction_scale(scale)
                log.info("hybrid head starts at %.4g x the closed form (fitted on train)", scale)
        initial_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        ckpt.save_atomic({"model": initial_state, "epoch": -1}, init_path)
        if len(val):
            _, initial_val, _ = evaluate_split(model, val, preparer, s)
            init_score = initial_val.score(s.kl_direction, s.early_stopping)
            log.info(
                "as initialised: val KL %.4g, median %.4g (%s)",
                initial_val.mean_kl(s.kl_direction),
                initial_val.median_kl(s.kl_direction),
                s.kl_direction,
            )
    resumed_from = start
    n_samples = s.samples_per_epoch or len(train)
    stopped = bad >= s.patience
    epoch = start
    while epoch < s.epochs and not stopped:
        t0 = time.perf_counter()
        model.train()
        losses, Y_hats, Ys = [], [], []
        progress = StepProgress(log, "train", epoch + 1, -(-n_samples // s.batch_size))
        for step, batch in enumerate(
            train.epoch_batches(
                epoch, s.seed, s.batch_size, n_samples, preparer, s.augment_spec, s.sampling_spec
            ),
            1,
        ):
            batch = batch.to(device)
            L, loss = _loss(model, batch, s)
            optimiser.zero_grad(set_to_none=True)
            loss.total.backward()
            optimiser.step()
            losses.append(float(loss.total.detach()) * len(batch.keys))
            Y_hats.append(covariance_from_cholesky(L.detach()).cpu().numpy())
            Ys.append(batch.Y.cpu().numpy())
            progress.tick(step, losses[-1] / len(batch.keys))
        train_metrics = metrics_of(np.concatenate(Y_hats), np.concatenate(Ys))
        val_loss, val_metrics, _ = evaluate_split(model, val, preparer, s)
        record = EpochRecord(
            epoch,
            sum(losses) / n_samples,
            train_metrics,
            val_loss,
            val_metrics,
            time.perf_counter() - t0,
            n_samples,
        )
        history.append(record)
        score = val_metrics.score(s.kl_direction, s.early_stopping)
        # The first trained epoch is the best so far whatever its score (NaN included): the
        # model handed back is always a trained one.
        if score < best_score or best_epoch < 0:
            best_score, best_kl, best_epoch, bad = (
                score,
                val_metrics.mean_kl(s.kl_direction),
                epoch,
                0,
            )
            ckpt.save_atomic(
                {"model": model.state_dict(), "epoch": epoch}, checkpoint_dir / ckpt.BEST
            )
        else:
            bad += 1
        stopped = bad >= s.patience
        ckpt.save_atomic(
            {
                "model": model.state_dict(),
                "optimiser": optimiser.state_dict(),
                "epoch": epoch,
                "best_val_kl": best_kl,
                "best_val_score": best_score,
                "best_epoch": best_epoch,
                "bad_epochs": bad,
                "initial_val": None if initial_val is None else asdict(initial_val),
                "initial_val_score": init_score,
                "history": [asdict(h) for h in history],
                "rng": ckpt.rng_states(),
                **(checkpoint_extra or {}),
            },
            last,
        )
        log.info(
            "epoch %d/%d: train loss %.4g KL %.4g, val KL %.4g, median %.4g (%s; best by %s: "
            "%.4g at %d) %.1f s, ETA %.0f s",
            epoch + 1,
            s.epochs,
            record.train_loss,
            train_metrics.mean_kl(s.kl_direction),
            val_metrics.mean_kl(s.kl_direction),
            val_metrics.median_kl(s.kl_direction),
            s.kl_direction,
            s.early_stopping,
            best_score,
            best_epoch + 1,
            record.seconds,
            eta_s([h.seconds for h in history[resumed_from:]], s.epochs - epoch - 1),
        )
        if on_epoch:
            on_epoch(record)
        epoch += 1
    if (checkpoint_dir / ckpt.BEST).is_file():
        model.load_state_dict(ckpt.load_checkpoint(checkpoint_dir / ckpt.BEST)["model"])
    improved = not (math.isfinite(init_score) and not best_score < init_score)
    if not improved:
        log.warning(
            "NO TRAINED EPOCH BEAT THE INITIALISATION: best epoch %d scores %.4g (%s, %s) "
            "against %.4g as initialised; the model is the best trained epoch, flagged "
            "improved_over_init=false",
            best_epoch + 1,
            best_score,
            s.early_stopping,
            s.kl_direction,
            init_score,
        )
    return FitResult(
        model,
        history,
        best_epoch,
        best_kl,
        stopped and epoch < s.epochs,
        resumed_from,
        checkpoint_dir,
        initial_val=initial_val,
        initial_val_score=init_score,
        best_val_score=best_score,
        improved_over_init=improved,
        initial_state=initial_state,
    )


def _record_from_dict(d: dict[str, Any]) -> EpochRecord:
    return EpochRecord(
        d["epoch"],
        d["train_loss"],
        CovarianceMetrics(**d["train"]),
        d["val_loss"],
        CovarianceMetrics(**d["val"]),
        d["seconds"],
        d["samples"],
    )
