"""Regression head: pooled scan features -> Cholesky factor of the predicted 6x6 covariance.

Parameterisation. The localization-error covariances span eigenvalues from about 1e-12 to 1e-1
(DESIGN.md), far beyond what raw network outputs can express linearly. The head predicts 21 raw
numbers r (row-major lower triangle) and builds

    p_i = exp(min(r_ii, LOG_PIVOT_MAX)) + diag_floor        (pivots, positive)
    V   = unit lower-triangular, V[i, j] = r_ij (i > j)
    L   = S P V,  S = diag(s), P = diag(p)
    Y_hat = L L^T = S P V V^T P S

``s`` (6,) is a fixed per-axis scale fitted once on the training covariances (`fit_axis_scale`);
L is the Cholesky factor of Y_hat (lower-triangular, positive diagonal), which the loss uses
directly so Y_hat is never factorised. Why this form: a covariance D R D (per-axis standard
deviations D over many decades, correlation R) has the factor D chol(R), so the row scale
p_i carries the decades on a log scale (exp, reach symmetric up and down) while V holds the
correlations with entries of order one; with the off-diagonals as plain outputs instead,
Adam stalled at KL ~ 10 on such targets. ``diag_floor`` (relative to s) keeps Y_hat positive
definite. The last layer starts at Ct = P V = I, so an untrained head predicts diag(s^2).

Twist order is the project's [u; omega] = (x, y, z, roll, pitch, yaw).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from neucov.errors import DataError

DIM = 6
N_RAW = DIM * (DIM + 1) // 2  # 21 lower-triangular entries
DEFAULT_DIAG_FLOOR = 1e-6
LOG_PIVOT_MAX = 30.0  # exp(30) = 1e13 relative to s: far beyond any covariance, finite in float32


def _tril(device: torch.device) -> tuple[Tensor, Tensor]:
    rows, cols = torch.tril_indices(DIM, DIM, device=device)
    return rows, cols


def raw_to_cholesky(
    raw: Tensor, axis_scale: Tensor, diag_floor: float = DEFAULT_DIAG_FLOOR
) -> Tensor:
    """(..., 21) raw outputs (row-major lower triangle) -> (..., 6, 6) Cholesky factor L = S Ct."""
    if raw.shape[-1] != N_RAW:
        raise ValueError(f"raw outputs must be (..., {N_RAW}), got {tuple(raw.shape)}")
    rows, cols = _tril(raw.device)
    on_diag = rows == cols
    V = raw.new_zeros((*raw.shape[:-1], DIM, DIM))
    V[..., rows, cols] = torch.where(on_diag, 1.0, raw)
    pivots = torch.exp(raw[..., on_diag].clamp(max=LOG_PIVOT_MAX)) + diag_floor
    return (axis_scale.to(raw) * pivots)[..., :, None] * V


def cholesky_to_raw(
    L: Tensor, axis_scale: Tensor, diag_floor: float = DEFAULT_DIAG_FLOOR
) -> Tensor:
    """Inverse of `raw_to_cholesky`: (..., 6, 6) factor -> (..., 21) raw outputs."""
    rows, cols = _tril(L.device)
    Ct = L / axis_scale.to(L)[:, None]
    pivots = torch.diagonal(Ct, dim1=-2, dim2=-1)
    V = Ct / pivots[..., :, None]
    log_pivots = torch.log((pivots - diag_floor).clamp_min(torch.finfo(L.dtype).tiny))
    return torch.where(rows == cols, log_pivots[..., rows], V[..., rows, cols])


def covariance_from_cholesky(L: Tensor) -> Tensor:
    """(..., 6, 6) Y = L L^T, computed in float64 (small eigenvalues survive)."""
    L = L.double()
    return L @ L.mT


def fit_axis_scale(Y_train: Tensor) -> Tensor:
    """Per-axis scale s (6,): the geometric mean over the training set of sqrt(Y_ii).

    The geometric mean rather than the arithmetic one because the variances spread over orders
    of magnitude with heavy tails (a few scans with wrong ICP minima); Y_train is (B, 6, 6) in
    [m^2, rad^2] units, and s is in [m, rad].
    """
    if Y_train.ndim != 3 or Y_train.shape[1:] != (DIM, DIM) or Y_train.shape[0] == 0:
        raise DataError(f"Y_train must be (B, 6, 6) with B > 0, got {tuple(Y_train.shape)}")
    variances = torch.diagonal(Y_train.double(), dim1=-2, dim2=-1)
    if not bool((variances > 0).all()):
        bad = int((variances <= 0).any(dim=1).nonzero()[0, 0])
        raise DataError(f"covariance {bad} has a non-positive variance: {variances[bad].tolist()}")
    return torch.exp(0.5 * torch.log(variances).mean(dim=0))


class CovarianceHead(nn.Module):
    """MLP from (B, F) pooled features to the (B, 6, 6) Cholesky factor L of Y_hat = L L^T.

    Parameters
    ----------
    in_features : F.
    hidden : widths of the Linear-ReLU layers.
    axis_scale : (6,) s from `fit_axis_scale`; ones until `set_axis_scale` is called.
    diag_floor : lower bound of the pivots of Ct.
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int] = (256, 128),
        axis_scale: Tensor | None = None,
        diag_floor: float = DEFAULT_DIAG_FLOOR,
    ):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_features
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.mlp = nn.Sequential(*layers)
        self.out = nn.Linear(width, N_RAW)
        self.diag_floor = diag_floor
        self.register_buffer("axis_scale", torch.ones(DIM))
        if axis_scale is not None:
            self.set_axis_scale(axis_scale)
        with torch.no_grad():
            self.out.weight.mul_(0.01)
            identity = cholesky_to_raw(torch.eye(DIM, dtype=torch.float64), torch.ones(DIM))
            self.out.bias.copy_(identity.to(self.out.bias))

    def set_axis_scale(self, axis_scale: Tensor) -> None:
        """Fix s (6,), positive, in [m, rad]; stored with the model's state."""
        axis_scale = torch.as_tensor(axis_scale, dtype=torch.float64)
        if axis_scale.shape != (DIM,) or not bool((axis_scale > 0).all()):
            raise ValueError(f"axis_scale must be 6 positive numbers, got {axis_scale.tolist()}")
        self.axis_scale.copy_(axis_scale.to(self.axis_scale))

    def forward(self, features: Tensor, closed_form: Tensor | None = None) -> Tensor:
        if closed_form is not None:
            raise DataError("a scan-only covariance head takes no closed form")
        raw = self.out(self.mlp(features))
        return raw_to_cholesky(raw, self.axis_scale, self.diag_floor)

    def extra_repr(self) -> str:
        log_scale = [round(math.log10(v), 2) for v in self.axis_scale.tolist()]
        return f"diag_floor={self.diag_floor:g}, log10(s)={log_scale}"


#: The matrix-log features are divided by this, so a closed form 1e4 times the axis scale's
#: square enters the MLP at about 1.
LOG_FEATURE_SCALE = 10.0
#: Eigenvalues of the scaled closed form below this fraction of its largest are raised to it
#: before the logarithm and the factorisation (a degenerate direction is then finite).
CLOSED_FORM_EIG_FLOOR = 1e-12


def closed_form_features(
    closed_form: Tensor,
    axis_scale: Tensor,
    log_scale: float | Tensor = 0.0,
    weight: float | Tensor = 0.0,
    log_mean: Tensor | None = None,
    mean_sum: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The hybrid head's view of a closed-form covariance C (B, 6, 6) [m^2, rad^2].

    Returns (features (B, 21), factor (B, 6, 6) float64): the lower triangle of log(S^-1 C S^-1)
    (off-diagonals times sqrt 2, so the features' norm is the Frobenius norm of the matrix log:
    eigenvalues and eigenvectors alike) divided by LOG_FEATURE_SCALE, and the Cholesky factor of
    the base the correction starts from. S = diag(axis_scale). The base is C itself, or with
    ``log_scale`` (log c) and ``weight`` w the log-Euclidean blend of c C with a covariance whose
    log(S^-1 . S^-1) is ``log_mean`` (the training mean, `mean_blend`):

        S expm((1 - w) log(S^-1 c C S^-1) + w log_mean) S

    or, with ``mean_sum`` (a covariance, (6, 6) [m^2, rad^2]), the sum c C + w mean_sum: the form
    of a covariance that carries one part of the error the mean does not (`regrid_covariance`'s
    d d^T), which a geometric blend would shrink towards the mean.

    Raises DataError when C is not finite.
    """
    C = closed_form.double()
    if C.shape[-2:] != (DIM, DIM):
        raise DataError(f"closed forms must be (B, 6, 6), got {tuple(C.shape)}")
    if not bool(torch.isfinite(C).all()):
        raise DataError("a closed-form covariance given to the hybrid head is not finite")
    s = axis_scale.to(C)
    w, V = _scaled_eigh(C, s)
    log_C = V @ torch.diag_embed(torch.log(w)) @ V.mT
    rows, cols = _tril(C.device)
    tri_weight = torch.where(rows == cols, 1.0, math.sqrt(2.0)).to(C)
    features = log_C[..., rows, cols] * tri_weight / LOG_FEATURE_SCALE
    if mean_sum is not None:
        c = torch.exp(torch.as_tensor(log_scale).to(C))
        base = c * (s[:, None] * (V @ torch.diag_embed(w) @ V.mT) * s[None, :])
        base = (base + torch.as_tensor(weight).to(C) * mean_sum.to(C)) / (s[:, None] * s[None, :])
    elif float(weight) == 0.0 and float(log_scale) == 0.0:
        base = V @ torch.diag_embed(w) @ V.mT
    else:
        mean = torch.zeros_like(log_C) if log_mean is None else log_mean.to(C)
        eye = torch.eye(DIM, dtype=C.dtype, device=C.device)
        b = torch.as_tensor(weight, dtype=C.dtype, device=C.device)
        log_base = (1 - b) * (log_C + torch.as_tensor(log_scale).to(C) * eye) + b * mean
        lw, LV = torch.linalg.eigh(0.5 * (log_base + log_base.mT))
        base = LV @ torch.diag_embed(torch.exp(lw)) @ LV.mT
    factor = s[:, None] * torch.linalg.cholesky(0.5 * (base + base.mT))
    return features, factor


def _scaled_eigh(Y: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
    """Eigen-decomposition of S^-1 sym(Y) S^-1, the eigenvalues floored at CLOSED_FORM_EIG_FLOOR
    times the largest (a degenerate direction stays finite under the logarithm)."""
    w, V = torch.linalg.eigh(0.5 * (Y + Y.mT) / (s[:, None] * s[None, :]))
    return w.clamp_min(CLOSED_FORM_EIG_FLOOR * w[..., -1:].clamp_min(torch.finfo(Y.dtype).tiny)), V


def scaled_log(Y: Tensor, axis_scale: Tensor) -> Tensor:
    """log(S^-1 Y S^-1) of a covariance (6, 6) or (B, 6, 6) [m^2, rad^2], eigenvalues floored
    as `closed_form_features` floors them."""
    Y = Y.double()
    w, V = _scaled_eigh(Y, axis_scale.to(Y))
    return V @ torch.diag_embed(torch.log(w)) @ V.mT


class ClosedFormCorrectionHead(CovarianceHead):
    """The hybrid head: pooled scan features and a closed-form covariance C in, the covariance
    as a learned correction of a base B made from C out.

        L = L_B M,   Y_hat = L_B (M M^T) L_B^T

    B is C (the point-to-plane Hessian's sigma^2 H^-1 at the ICP result), or after
    `set_mean_blend` its blend with the training mean covariance (`closed_form_features`); L_B
    its Cholesky factor, M a lower-triangular factor in B's whitened frame built from the MLP's
    21 raw outputs exactly as `raw_to_cholesky` builds L (axis scale one: M M^T is the
    correction, log-Cholesky parameterised). The MLP sees the scan's features beside the 21
    matrix-log features of C (`closed_form_features`), so the correction can depend on the
    closed form's eigen-structure (a degenerate direction) and on what the scan shows. The last
    layer starts at M = I (M = sqrt(c) I after `set_correction_scale`): an untrained hybrid
    predicts its base. ``axis_scale`` only scales the features (fitted on the training targets
    as for the scan-only head).
    """

    def __init__(
        self,
        in_features: int,
        hidden: Sequence[int] = (256, 128),
        axis_scale: Tensor | None = None,
        diag_floor: float = DEFAULT_DIAG_FLOOR,
    ):
        super().__init__(in_features + N_RAW, hidden, axis_scale, diag_floor)
        # The base the correction starts from (`set_mean_blend`); zeros: the closed form itself.
        self.register_buffer("prior_log_scale", torch.zeros((), dtype=torch.float64))
        self.register_buffer("prior_weight", torch.zeros((), dtype=torch.float64))
        self.register_buffer("prior_log_mean", torch.zeros(DIM, DIM, dtype=torch.float64))
        # `set_mean_sum`: the base is c C + w mean; NaN (the default): the log-Euclidean blend.
        self.register_buffer(
            "prior_mean_sum", torch.full((DIM, DIM), torch.nan, dtype=torch.float64)
        )

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Models saved before the blend existed have no prior buffers: their base is C; before
        # the sum existed, no prior_mean_sum: their base is the blend.
        state_dict.setdefault(
            prefix + "prior_mean_sum", torch.full_like(self.prior_mean_sum, torch.nan)
        )
        for name in ("prior_log_scale", "prior_weight", "prior_log_mean"):
            state_dict.setdefault(prefix + name, torch.zeros_like(getattr(self, name)))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def set_mean_blend(self, scale: float, weight: float, mean_covariance: Tensor) -> None:
        """Start from the log-Euclidean blend of scale * C with the training mean covariance,
        weight w in [0, 1] (`neucov.learning.loss.fit_mean_blend`); the correction starts at
        M = I, so an untrained hybrid predicts the blend. Call after `set_axis_scale`."""
        if not scale > 0 or not 0.0 <= weight <= 1.0:
            raise ValueError(f"blend needs scale > 0 and 0 <= weight <= 1, got {scale}, {weight}")
        with torch.no_grad():
            self.prior_log_scale.fill_(math.log(scale))
            self.prior_weight.fill_(float(weight))
            self.prior_log_mean.copy_(scaled_log(torch.as_tensor(mean_covariance), self.axis_scale))
            identity = cholesky_to_raw(torch.eye(DIM, dtype=torch.float64), torch.ones(DIM))
            self.out.bias.copy_(identity.to(self.out.bias))

    def set_mean_sum(self, scale: float, weight: float, mean_covariance: Tensor) -> None:
        """Start from scale * C + weight * the training mean covariance
        (`neucov.learning.loss.fit_mean_sum`); the correction starts at M = I, so an untrained
        hybrid predicts that sum. Call after `set_axis_scale`."""
        if not scale > 0 or not weight >= 0:
            raise ValueError(f"sum needs scale > 0 and weight >= 0, got {scale}, {weight}")
        with torch.no_grad():
            self.prior_log_scale.fill_(math.log(scale))
            self.prior_weight.fill_(float(weight))
            self.prior_mean_sum.copy_(torch.as_tensor(mean_covariance, dtype=torch.float64))
            identity = cholesky_to_raw(torch.eye(DIM, dtype=torch.float64), torch.ones(DIM))
            self.out.bias.copy_(identity.to(self.out.bias))

    def set_correction_scale(self, scale: float) -> None:
        """Start the correction at M = sqrt(scale) I: an untrained hybrid then predicts
        scale * C (the closed form calibrated on the training set, `fit_closed_form_scale`)."""
        if not scale > 0:
            raise ValueError(f"correction scale must be positive, got {scale}")
        rows, cols = _tril(self.out.bias.device)
        with torch.no_grad():
            identity = cholesky_to_raw(torch.eye(DIM, dtype=torch.float64), torch.ones(DIM))
            bias = identity + torch.where(rows == cols, 0.5 * math.log(scale), 0.0).double()
            self.out.bias.copy_(bias.to(self.out.bias))

    def forward(self, features: Tensor, closed_form: Tensor | None = None) -> Tensor:
        if closed_form is None:
            raise DataError(
                "this covariance model is a hybrid: it needs the closed-form covariance at the "
                "ICP result beside each scan"
            )
        if closed_form.shape != (len(features), DIM, DIM):
            raise DataError(
                f"closed forms must be ({len(features)}, 6, 6), got {tuple(closed_form.shape)}"
            )
        with torch.no_grad():
            summed = bool(torch.isfinite(self.prior_mean_sum).all())
            cf_features, factor = closed_form_features(
                closed_form,
                self.axis_scale,
                self.prior_log_scale,
                self.prior_weight,
                self.prior_log_mean,
                self.prior_mean_sum if summed else None,
            )
        raw = self.out(self.mlp(torch.cat((features, cf_features.to(features)), dim=1)))
        M = raw_to_cholesky(raw, torch.ones_like(self.axis_scale), self.diag_floor)
        return (factor @ M.double()).to(features.dtype)


def make_head(
    in_features: int, hidden: Sequence[int], diag_floor: float, closed_form_input: bool
) -> CovarianceHead:
    """The scan-only head, or the hybrid one when the network takes a closed form."""
    cls = ClosedFormCorrectionHead if closed_form_input else CovarianceHead
    return cls(in_features, hidden, diag_floor=diag_floor)
