"""The paper's covariance loss and metrics: Gaussian KL divergence plus Huber on the upper triangle.

    loss = alpha * KL(N(0, Y_hat) || N(0, Y_gt)) + beta * sum_{i <= j} Huber_delta(Y_hat - Y_gt)_ij

with alpha = 0.1, beta = 0.9 (paper), averaged over the batch. Everything is computed in float64:
the covariances span eigenvalues 1e-12 to 1e-1 (DESIGN.md), beyond float32's reach.

KL between zero-mean Gaussians, with L_p, L_q the Cholesky factors of Y_p, Y_q:

    KL(N(0, Y_p) || N(0, Y_q)) = 0.5 * (||L_q^-1 L_p||_F^2 - 6 + 2 sum log diag L_q
                                        - 2 sum log diag L_p)

Regularisation: a covariance that is factorised here (the ground truth, or a prediction passed
as a matrix) is first symmetrised and given a diagonal
``RESOLUTION_VAR + (JITTER_REL * mean(diag(Y)) + JITTER_ABS) I``.

RESOLUTION_VAR = diag((1 mm)^2 x 3, (0.1 mrad)^2 x 3) is the resolution below which the Monte
Carlo targets carry no information: trials that converge to the same minimum end on the same pose
to machine precision, so the uncentred Y of a scan is often rank-deficient (eigenvalues of 1e-22
next to 1e-2 were measured on simulated streets) and a KL against it would only measure the
jitter (values of 1e9 and more). Every KL in neucov (the loss, the metrics, Table 2) uses this
one regularisation, on both sides, for every method alike: the loss floors the prediction
L_hat L_hat^T exactly as the metrics do, so the number the optimiser lowers is the number Table 2
reports (one regularisation for loss and metrics). Pass ``resolution_var=None`` for the bare KL.
The relative jitter (1e-12 of the mean variance) and the absolute 1e-18 only keep an all-zero
matrix factorisable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from neucov.errors import DataError
from neucov.learning.train_config import TrainConfig

DIM = 6
JITTER_REL = 1e-12
JITTER_ABS = 1e-18
RESOLUTION_STD_M = 1e-3
RESOLUTION_STD_RAD = 1e-4
RESOLUTION_VAR = (RESOLUTION_STD_M**2,) * 3 + (RESOLUTION_STD_RAD**2,) * 3
# The paper's weights and Huber delta, the train section's defaults (declared there once).
_TRAIN = TrainConfig()
ALPHA = _TRAIN.alpha
BETA = _TRAIN.beta
AXES = {"x": 0, "y": 1, "z": 2, "roll": 3, "pitch": 4, "yaw": 5}


def regularised_cholesky(
    Y: Tensor,
    jitter_rel: float = JITTER_REL,
    jitter_abs: float = JITTER_ABS,
    resolution_var: tuple[float, ...] | None = RESOLUTION_VAR,
) -> Tensor:
    """(..., 6, 6) float64 Cholesky factor of sym(Y) + diag(resolution_var) + eps I (see the
    module docstring)."""
    if Y.shape[-2:] != (DIM, DIM):
        raise ValueError(f"covariances must be (..., 6, 6), got {tuple(Y.shape)}")
    Y = Y.double()
    Y = 0.5 * (Y + Y.mT)
    mean_variance = torch.diagonal(Y, dim1=-2, dim2=-1).mean(-1).clamp_min(0.0)
    eps = jitter_rel * mean_variance + jitter_abs
    eye = torch.eye(DIM, dtype=Y.dtype, device=Y.device)
    floor = (
        0.0
        if resolution_var is None
        else torch.diag(torch.tensor(resolution_var, dtype=Y.dtype, device=Y.device))
    )
    L, info = torch.linalg.cholesky_ex(Y + floor + eps[..., None, None] * eye)
    if bool((info != 0).any()):
        bad = tuple((info != 0).nonzero()[0].tolist())
        eigenvalues = torch.linalg.eigvalsh(Y[bad]).tolist()
        raise DataError(
            f"covariance at batch index {list(bad)} is not positive definite even with jitter "
            f"{float(eps[bad]):.3g}: eigenvalues {eigenvalues}"
        )
    return L


def gaussian_kl_cholesky(L_p: Tensor, L_q: Tensor) -> Tensor:
    """(...,) KL(N(0, L_p L_p^T) || N(0, L_q L_q^T)) from lower-triangular factors (float64)."""
    L_p, L_q = L_p.double(), L_q.double()
    M = torch.linalg.solve_triangular(L_q, L_p, upper=False)
    trace = M.square().sum(dim=(-2, -1))
    log_det_q = 2 * torch.log(torch.diagonal(L_q, dim1=-2, dim2=-1)).sum(-1)
    log_det_p = 2 * torch.log(torch.diagonal(L_p, dim1=-2, dim2=-1).abs()).sum(-1)
    return 0.5 * (trace - DIM + log_det_q - log_det_p)


def gaussian_kl(
    Y_p: Tensor, Y_q: Tensor, resolution_var: tuple[float, ...] | None = RESOLUTION_VAR
) -> Tensor:
    """(...,) KL(N(0, Y_p) || N(0, Y_q)) of (..., 6, 6) covariances, both regularised."""
    return gaussian_kl_cholesky(
        regularised_cholesky(Y_p, resolution_var=resolution_var),
        regularised_cholesky(Y_q, resolution_var=resolution_var),
    )


def upper_triangle(Y: Tensor) -> Tensor:
    """(..., 21) upper-triangle entries (i <= j, row-major) of (..., 6, 6) matrices."""
    rows, cols = torch.triu_indices(DIM, DIM, device=Y.device)
    return Y[..., rows, cols]


def huber_upper(Y_hat: Tensor, Y_gt: Tensor, delta: float = 1.0) -> Tensor:
    """(...,) sum over the 21 upper-triangle entries of Huber_delta(Y_hat - Y_gt), float64."""
    diff = upper_triangle(Y_hat.double()) - upper_triangle(Y_gt.double())
    return F.huber_loss(diff, torch.zeros_like(diff), reduction="none", delta=delta).sum(-1)


@dataclass(frozen=True)
class CovarianceLoss:
    """Batch means (0-dim float64 tensors): total = alpha * kl + beta * huber."""

    total: Tensor
    kl: Tensor
    huber: Tensor


def covariance_loss(
    L_hat: Tensor,
    Y_gt: Tensor,
    alpha: float = ALPHA,
    beta: float = BETA,
    delta: float = _TRAIN.huber_delta,
    direction: str = "prediction_to_target",
) -> CovarianceLoss:
    """The paper's loss for (B, 6, 6) predicted factors L_hat (Y_hat = L_hat L_hat^T) and Y_gt.

    Y_gt is in [m^2, rad^2], twist order [u; omega]. Both Y_hat = L_hat L_hat^T and Y_gt are
    regularised as the module says (the same regularisation as :func:`covariance_metrics`), so
    ``kl`` equals the metrics' KL of the same prediction in ``direction`` (`directed_kl`).
    """
    if L_hat.shape != Y_gt.shape:
        raise ValueError(f"L_hat {tuple(L_hat.shape)} and Y_gt {tuple(Y_gt.shape)} differ")
    L_hat = L_hat.double()
    Y_hat = L_hat @ L_hat.mT
    kl = directed_kl(Y_hat, Y_gt, direction).mean()
    huber = huber_upper(Y_hat, Y_gt, delta).mean()
    return CovarianceLoss(alpha * kl + beta * huber, kl, huber)


def mae_upper(Y_hat: Tensor, Y_gt: Tensor) -> Tensor:
    """Mean absolute error over the 21 upper-triangle entries and the batch (0-dim, float64)."""
    return (upper_triangle(Y_hat.double()) - upper_triangle(Y_gt.double())).abs().mean()


def mae_axis(Y_hat: Tensor, Y_gt: Tensor, axis: str) -> Tensor:
    """Mean absolute error of one axis's variance Y[a, a] over the batch (0-dim, float64).

    The paper reports MAE "for x, y and yaw" without defining it further; this reads it as the
    error of that axis's diagonal entry. ``axis`` is one of x, y, z, roll, pitch, yaw.
    """
    a = AXES[axis]
    return (Y_hat[..., a, a].double() - Y_gt[..., a, a].double()).abs().mean()


#: The two directions of the KL between a prediction and its target (`train.kl_direction`).
KL_DIRECTIONS = ("prediction_to_target", "target_to_prediction")


def directed_kl(
    Y_hat: Tensor,
    Y_gt: Tensor,
    direction: str = "prediction_to_target",
    resolution_var: tuple[float, ...] | None = RESOLUTION_VAR,
) -> Tensor:
    """(...,) KL(N(0, Y_hat) || N(0, Y_gt)) ("prediction_to_target", the paper's) or
    KL(N(0, Y_gt) || N(0, Y_hat)) ("target_to_prediction").

    Why both. When a target is one draw of a random matrix, as the deployment regime's uncentred
    Y = b b^T + (small spread) is (b: ICP's error against this scan's prior map, which the map's
    noise sets and the scan cannot show), the paper's direction is minimised by predicting
    almost nothing: on the demo's test scans the zero matrix scores the same median KL as the
    trained models (2.323), below the Hessian's 6.85. The other direction is, up to a constant
    per target, the Gaussian negative log-likelihood of the target's errors under the
    prediction: a proper scoring rule, minimised in expectation by the covariance of b itself.
    """
    if direction not in KL_DIRECTIONS:
        raise ValueError(f"KL direction must be one of {KL_DIRECTIONS}, got {direction!r}")
    if direction == "target_to_prediction":
        Y_hat, Y_gt = Y_gt, Y_hat
    return gaussian_kl(Y_hat, Y_gt, resolution_var)


@torch.no_grad()
def fit_closed_form_scale(
    Y: Tensor,
    C: Tensor,
    direction: str = "prediction_to_target",
    log10_range: tuple[float, float] = (-4.0, 5.0),
    step: float = 0.02,
) -> float:
    """The scale c > 0 that minimises the mean KL (in ``direction``) of c * C against Y over a
    set of scans: (B, 6, 6) targets and closed forms, searched on a log10 grid (the mean KL of a
    scaled covariance is unimodal in log c). Returns c; DataError when nothing is finite."""
    Y, C = torch.as_tensor(Y, dtype=torch.float64), torch.as_tensor(C, dtype=torch.float64)
    finite = torch.isfinite(Y).all(dim=(-2, -1)) & torch.isfinite(C).all(dim=(-2, -1))
    if not bool(finite.any()):
        raise DataError("fit_closed_form_scale: no scan with a finite target and closed form")
    Y, C = Y[finite], C[finite]
    grid = torch.arange(log10_range[0], log10_range[1] + step / 2, step, dtype=torch.float64)
    means = torch.stack([directed_kl(10.0**g * C, Y, direction).mean() for g in grid])
    return float(10.0 ** grid[int(torch.argmin(means))])


@torch.no_grad()
def _finite_pairs(Y: Tensor, C: Tensor, what: str) -> tuple[Tensor, Tensor]:
    """The (target, closed form) pairs of float64 (B, 6, 6) that are both finite; DataError
    naming ``what`` when none is."""
    Y, C = torch.as_tensor(Y, dtype=torch.float64), torch.as_tensor(C, dtype=torch.float64)
    finite = torch.isfinite(Y).all(dim=(-2, -1)) & torch.isfinite(C).all(dim=(-2, -1))
    if not bool(finite.any()):
        raise DataError(f"{what}: no scan with a finite target and closed form")
    return Y[finite], C[finite]


def fit_mean_blend(
    Y: Tensor,
    C: Tensor,
    scale: float,
    axis_scale: Tensor,
    direction: str = "prediction_to_target",
    step: float = 0.05,
) -> tuple[float, Tensor]:
    """The weight w in [0, 1] of the training mean covariance in the hybrid's base, the
    log-Euclidean blend of scale * C with it (`neucov.models.head.closed_form_features`) that
    minimises the mean KL (in ``direction``) over a set of scans; w = 0 is the calibrated closed
    form, w = 1 the mean covariance. Returns (w, the mean covariance (6, 6)). Measured on the
    study's 600 training scans (KL(Y || Y_hat)): w = 0.55, mean 8.09 and median 7.63, against
    8.44 / 8.08 for the calibrated Hessian and 8.38 / 7.67 for the mean covariance."""
    from neucov.models.head import closed_form_features, scaled_log

    Y, C = _finite_pairs(Y, C, "fit_mean_blend")
    mean = Y.mean(dim=0)
    log_mean = scaled_log(mean, axis_scale)
    weights = torch.arange(0.0, 1.0 + step / 2, step, dtype=torch.float64).clamp(max=1.0)
    means = []
    for w in weights:
        _, factor = closed_form_features(C, axis_scale, math.log(scale), w, log_mean)
        means.append(directed_kl(factor @ factor.mT, Y, direction).mean())
    return float(weights[int(torch.argmin(torch.stack(means)))]), mean


def fit_mean_sum(
    Y: Tensor,
    C: Tensor,
    axis_scale: Tensor,
    direction: str = "prediction_to_target",
    log10_range: tuple[float, float] = (-2.0, 3.0),
    step: float = 0.05,
) -> tuple[float, float, Tensor]:
    """(c, w, the training mean covariance (6, 6)) of the hybrid's summed base c C + w mean
    (`neucov.models.head.closed_form_features`) that minimise the mean KL (in ``direction``)
    over a set of scans: c on a log grid over ``log10_range`` (steps of 0.1), w in
    [step, 1] (w > 0 keeps a closed form of low rank, such as the shifted grids' d d^T,
    factorisable)."""
    from neucov.models.head import closed_form_features

    Y, C = _finite_pairs(Y, C, "fit_mean_sum")
    mean = Y.mean(dim=0)
    best = (float("inf"), 1.0, 1.0)
    for log10_c in torch.arange(log10_range[0], log10_range[1] + 1e-9, 0.1, dtype=torch.float64):
        for w in torch.arange(step, 1.0 + step / 2, step, dtype=torch.float64):
            c = float(10.0**log10_c)
            _, factor = closed_form_features(C, axis_scale, math.log(c), w, mean_sum=mean)
            kl = float(directed_kl(factor @ factor.mT, Y, direction).mean())
            if kl < best[0]:
                best = (kl, c, float(w))
    return best[1], best[2], mean


@dataclass(frozen=True)
class CovarianceMetrics:
    """Batch averages: KL(N(0, Y_hat) || N(0, Y_gt)), MAE (upper triangle), MAE of x, y, yaw;
    the median KL over the batch's scans (robust to the few targets that set the mean); and
    ``kl_target``, ``kl_target_median``: the same of KL(N(0, Y_gt) || N(0, Y_hat))."""

    kl: float
    mae_upper: float
    mae_x: float
    mae_y: float
    mae_yaw: float
    kl_median: float = float("nan")
    kl_target: float = float("nan")
    kl_target_median: float = float("nan")

    def mean_kl(self, direction: str) -> float:
        """The mean KL in ``direction`` (KL_DIRECTIONS)."""
        return self.kl if direction == "prediction_to_target" else self.kl_target

    def median_kl(self, direction: str) -> float:
        """The median KL in ``direction``."""
        return self.kl_median if direction == "prediction_to_target" else self.kl_target_median

    def score(self, direction: str, statistic: str) -> float:
        """The early-stopping score: the mean ("mean_kl") or median ("median_kl") KL in
        ``direction``."""
        return self.median_kl(direction) if statistic == "median_kl" else self.mean_kl(direction)


@torch.no_grad()
def covariance_metrics(Y_hat: Tensor, Y_gt: Tensor) -> CovarianceMetrics:
    """Metrics of (B, 6, 6) predictions against ground truth (both regularised for the KL)."""
    kl = gaussian_kl(Y_hat, Y_gt)
    kl_target = gaussian_kl(Y_gt, Y_hat)

    def median(values: Tensor) -> float:
        # torch.median takes the lower middle of an even count; the metric is the usual median.
        return float(torch.quantile(values, 0.5)) if values.numel() else float("nan")

    return CovarianceMetrics(
        kl=float(kl.mean()),
        kl_median=median(kl),
        kl_target=float(kl_target.mean()),
        kl_target_median=median(kl_target),
        mae_upper=float(mae_upper(Y_hat, Y_gt)),
        mae_x=float(mae_axis(Y_hat, Y_gt, "x")),
        mae_y=float(mae_axis(Y_hat, Y_gt, "y")),
        mae_yaw=float(mae_axis(Y_hat, Y_gt, "yaw")),
    )
