"""Forward passes without gradients: prepared scans -> predicted covariances, and the metrics
of a split. Training, evaluation and the logged MLflow model all predict through here."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from neucov.learning.loss import CovarianceMetrics, covariance_metrics
from neucov.models import covariance_from_cholesky


def choose_device(preference: str = "auto") -> torch.device:
    """cuda when asked for or (auto) when torch sees a GPU, else cpu."""
    if preference == "cuda" or (preference == "auto" and torch.cuda.is_available()):
        return torch.device("cuda")
    return torch.device("cpu")


def model_device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


@torch.no_grad()
def predict_cholesky(
    model: torch.nn.Module,
    scans: Sequence[tuple[Tensor, Tensor]],
    batch_size: int = 8,
    closed_forms: np.ndarray | Tensor | None = None,
) -> Tensor:
    """(B, 6, 6) float32 factors L (Y_hat = L L^T) of prepared scans, in eval mode, on CPU.

    ``closed_forms`` (B, 6, 6) [m^2, rad^2]: each scan's closed form at its ICP result, which a
    hybrid network needs (None for a scan-only one)."""
    was_training = model.training
    model.eval()
    device = model_device(model)
    C = None if closed_forms is None else torch.as_tensor(closed_forms, dtype=torch.float64)
    if C is not None and C.shape != (len(scans), 6, 6):
        raise ValueError(f"closed forms must be ({len(scans)}, 6, 6), got {tuple(C.shape)}")
    out = []
    try:
        for start in range(0, len(scans), batch_size):
            chunk = [(p.to(device), r.to(device)) for p, r in scans[start : start + batch_size]]
            C_chunk = None if C is None else C[start : start + batch_size].to(device)
            out.append(model(chunk, C_chunk).cpu())
    finally:
        model.train(was_training)
    return torch.cat(out) if out else torch.zeros((0, 6, 6))


def predict_covariances(
    model: torch.nn.Module,
    scans: Sequence[tuple[Tensor, Tensor]],
    batch_size: int = 8,
    closed_forms: np.ndarray | Tensor | None = None,
) -> np.ndarray:
    """(B, 6, 6) float64 Y_hat [m^2, rad^2], twist order [u; omega], of prepared scans (a
    hybrid network's closed forms as in `predict_cholesky`)."""
    L = predict_cholesky(model, scans, batch_size, closed_forms)
    return covariance_from_cholesky(L).numpy()


def metrics_of(Y_hat: np.ndarray, Y_gt: np.ndarray) -> CovarianceMetrics:
    """KL and MAE of (B, 6, 6) predictions against targets (see `neucov.learning.loss`)."""
    return covariance_metrics(torch.as_tensor(Y_hat), torch.as_tensor(Y_gt))


def metrics_dict(m: CovarianceMetrics, prefix: str) -> dict[str, float]:
    """{prefix_kl, prefix_kl_median, prefix_kl_target, prefix_kl_target_median, prefix_mae,
    prefix_mae_x, prefix_mae_y, prefix_mae_yaw}."""
    return {
        f"{prefix}_kl": m.kl,
        f"{prefix}_kl_median": m.kl_median,
        f"{prefix}_kl_target": m.kl_target,
        f"{prefix}_kl_target_median": m.kl_target_median,
        f"{prefix}_mae": m.mae_upper,
        f"{prefix}_mae_x": m.mae_x,
        f"{prefix}_mae_y": m.mae_y,
        f"{prefix}_mae_yaw": m.mae_yaw,
    }
