"""`evaluate_model`: learned models against the baselines on the test split, as the paper's
Table 2, and their predictions written to the predictions table.

Rows: every model given (the edge finds the best run by validation KL per variant in MLflow:
PointNet++, Cylinder3D, Cylinder3D pretrained), with the paper's KL beside it for reference,
and the baselines a learned model must beat: the training set's mean covariance and the
closed-form Hessian and Censi estimates stored in the covariances table. A closed-form estimate
that is singular for a scan (degenerate geometry) cannot enter the KL; such scans are counted.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neucov import tables
from neucov.config import NeucovConfig
from neucov.errors import DataError
from neucov.icp.factory import engine_name
from neucov.learning.loss import gaussian_kl, mae_axis, mae_upper
from neucov.learning.predictor import ScanCovarianceModel
from neucov.learning.trainset import ScanStore, Target, load_targets
from neucov.models.backbones import BACKBONES
from neucov.store import CovarianceStore, icp_closed_form

SINGULAR_RATIO = 1e-12
#: Table 2's variants: the paper's (every backbone, then the pre-trained ones), then the hybrids
#: (scan and the closed form at the ICP result, `neucov.models.head.ClosedFormCorrectionHead`:
#: the Hessian's, then the shifted grids').
VARIANTS = (
    [b.name for b in BACKBONES.values()]
    + [f"{b.name}-pretrained" for b in BACKBONES.values() if b.segmentation]
    + [f"{b.name}-{kind}" for kind in ("hybrid", "regrid") for b in BACKBONES.values()]
    + [
        f"{b.name}-{kind}-pretrained"
        for kind in ("hybrid", "regrid")
        for b in BACKBONES.values()
        if b.segmentation
    ]
)
_KIND_LABELS = {"hybrid": "hybrid", "regrid": "hybrid on the shifted grids"}
LABELS = {
    **{b.name: b.label for b in BACKBONES.values()},
    **{f"{b.name}-pretrained": f"{b.label} pretrained" for b in BACKBONES.values()},
    **{
        f"{b.name}-{kind}{tail}": f"{b.label} {label}{tail.replace('-', ' ')}"
        for kind, label in _KIND_LABELS.items()
        for tail in ("", "-pretrained")
        for b in BACKBONES.values()
    },
}
PAPER_KL = {
    **{b.name: b.paper_kl for b in BACKBONES.values() if b.paper_kl is not None},
    **{
        f"{b.name}-pretrained": b.paper_kl_pretrained
        for b in BACKBONES.values()
        if b.paper_kl_pretrained is not None
    },
}


@dataclass(frozen=True)
class Table2Row:
    """One method on the test split (KL and MAE as in `neucov.learning.loss`)."""

    method: str
    kind: str  # "model", "untrained" (a model's starting point), "baseline" or "reference"
    kl: float  # mean, floored (the loss's regularisation)
    mae: float
    mae_x: float
    mae_y: float
    mae_yaw: float
    n_scans: int
    n_invalid: int
    paper_kl: float | None = None
    model_uri: str | None = None
    kl_median: float = float("nan")
    kl_bare_mean: float = float("nan")
    kl_bare_median: float = float("nan")
    kl_per_scan: np.ndarray | None = None  # (B,) floored, NaN where invalid
    kl_target_median: float = float("nan")  # KL(N(0, Y) || N(0, Y_hat)), floored
    kl_target_mean: float = float("nan")
    kl_target_per_scan: np.ndarray | None = None


@dataclass(frozen=True)
class Table2:
    """Table 2 as rows and markdown; ``n_singular_targets`` counts test targets whose smallest
    eigenvalue is below 1e-12 of their largest (the KL of every method is then set by the
    loss's jitter, not by the prediction); ``keys`` are the (sequence, frame) of the scored test
    scans, in the order of every row's per-scan arrays."""

    rows: list[Table2Row]
    markdown: str
    prediction_files: list[Path]
    n_singular_targets: int = 0
    keys: tuple[tuple[str, int], ...] = ()


def row_for(method: str, kind: str, Y_hat: np.ndarray, Y_gt: np.ndarray, **extra) -> Table2Row:
    """Metrics of (B, 6, 6) predictions; scans whose prediction is not a finite positive
    definite matrix are left out of every metric and counted in ``n_invalid``."""
    from neucov.learning.table2 import kl_per_scan

    valid = np.array([_usable(y) for y in Y_hat], dtype=bool)
    if not valid.any():
        nan = float("nan")
        return Table2Row(method, kind, nan, nan, nan, nan, nan, len(Y_hat), len(Y_hat), **extra)
    p, g = torch.as_tensor(Y_hat[valid]), torch.as_tensor(Y_gt[valid])
    per_scan = np.full(len(Y_hat), np.nan)
    per_scan[valid] = kl_per_scan(Y_hat[valid], Y_gt[valid])
    per_scan_target = np.full(len(Y_hat), np.nan)
    per_scan_target[valid] = kl_per_scan(
        Y_hat[valid], Y_gt[valid], direction="target_to_prediction"
    )
    bare = kl_per_scan(Y_hat[valid], Y_gt[valid], floored=False)
    bare = bare[np.isfinite(bare)]
    return Table2Row(
        method,
        kind,
        float(gaussian_kl(p, g).mean()),
        float(mae_upper(p, g)),
        float(mae_axis(p, g, "x")),
        float(mae_axis(p, g, "y")),
        float(mae_axis(p, g, "yaw")),
        int(valid.sum()),
        int((~valid).sum()),
        kl_median=float(np.nanmedian(per_scan)),
        kl_bare_mean=float(bare.mean()) if len(bare) else float("nan"),
        kl_bare_median=float(np.median(bare)) if len(bare) else float("nan"),
        kl_per_scan=per_scan,
        kl_target_median=float(np.nanmedian(per_scan_target)),
        kl_target_mean=float(np.nanmean(per_scan_target)),
        kl_target_per_scan=per_scan_target,
        **extra,
    )


def _usable(Y: np.ndarray) -> bool:
    if not np.all(np.isfinite(Y)):
        return False
    try:
        from neucov.learning.loss import regularised_cholesky

        regularised_cholesky(torch.as_tensor(Y))
    except DataError:
        return False
    return True


def closed_form(targets: list[Target], which: str) -> np.ndarray:
    """(B, 6, 6) the targets' own closed-form estimate (``which``: one of
    `neucov.store.CLOSED_FORMS`), from the same covariance-store rows as the targets (NaN where
    the table has none)."""
    return np.stack([t.closed_form(which) for t in targets])


#: Table 2's closed-form rows: label, kind, column. At the ICP result they are baselines (what a
#: deployed system has); at the ground truth, references.
CLOSED_FORM_ROWS = (
    ("Hessian at the ICP result", "baseline", "hessian_icp"),
    ("Censi at the ICP result", "baseline", "censi_icp"),
    ("Hessian at ground truth", "reference", "hessian"),
    ("Censi at ground truth", "reference", "censi"),
)


def markdown_table(rows: list[Table2Row]) -> str:
    """The paper's Table 2 layout, baselines below the models, the paper's KL on the side."""

    def f(v: float | None) -> str:
        return "" if v is None else ("nan" if v != v else f"{v:.4g}")

    lines = [
        "| method | KL median | KL mean | bare KL median | bare KL mean | KL(Y‖Ŷ) median "
        "| KL(Y‖Ŷ) mean | MAE | MAE x | MAE y | MAE yaw | scans (invalid) | paper KL |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.method} | {f(r.kl_median)} | {f(r.kl)} | {f(r.kl_bare_median)} "
            f"| {f(r.kl_bare_mean)} | {f(r.kl_target_median)} | {f(r.kl_target_mean)} "
            f"| {f(r.mae)} | {f(r.mae_x)} | {f(r.mae_y)} | "
            f"{f(r.mae_yaw)} | {r.n_scans} ({r.n_invalid}) | {f(r.paper_kl)} |"
        )
    return "\n".join(lines)


def write_predictions(
    root: str | Path,
    targets: list[Target],
    Y_hat: np.ndarray,
    model_uri: str,
    model_name: str,
    config_hash: str,
) -> list[str]:
    """Upsert one row per (scan, model) into the predictions table; returns the table written."""
    now = dt.datetime.now(dt.UTC)
    for seq in sorted({t.sequence for t in targets}):
        rows = [
            {
                "frame": t.frame,
                "split": t.split,
                "cov": y,
                "model_uri": model_uri,
                "model_name": model_name,
                "created_at": now,
            }
            for t, y in zip(targets, Y_hat, strict=True)
            if t.sequence == seq
        ]
        tables.write(
            root,
            "predictions",
            tables.to_table("predictions", rows, seq),
            {"config_hash": config_hash, "model_uri": model_uri},
        )
    return [str(root)]


def calibrated_closed_form_rows(
    train: list[Target], test: list[Target], direction: str
) -> list[Table2Row]:
    """The closed forms at the ICP result times one scale fitted on the training split (the
    mean KL in ``direction``, `fit_closed_form_scale`): the strongest closed-form baseline a
    deployed system could have without learning, the one a hybrid must beat."""
    from neucov.learning.loss import fit_closed_form_scale

    rows = []
    Y_train, Y_gt = np.stack([t.Y for t in train]), np.stack([t.Y for t in test])
    for label, kind, column in CLOSED_FORM_ROWS:
        C_train, C_test = closed_form(train, column), closed_form(test, column)
        usable = np.isfinite(C_train).all(axis=(1, 2)).any() and np.isfinite(C_test).all()
        if kind != "baseline" or not usable:
            continue
        scale = fit_closed_form_scale(torch.as_tensor(Y_train), torch.as_tensor(C_train), direction)
        rows.append(
            row_for(f"{label} x {scale:.3g} (scale fitted on train)", kind, scale * C_test, Y_gt)
        )
    return rows


#: The predictions table's model URI of a model's starting point: the model's own URI + this.
UNTRAINED_SUFFIX = "#untrained"


def untrained_label(label: str) -> str:
    """The Table 2 row of a model's starting point (its initialisation, for a hybrid the initial
    blend of the calibrated closed form and the training mean)."""
    return f"{label}, untrained starting point"


#: Scans read and predicted at once by `evaluate_model`.
PREDICT_BATCH = 64


def _raw_batches(store: ScanStore, targets: list[Target], size: int):
    for i in range(0, len(targets), size):
        yield (
            i,
            [
                (s.points_velo, s.reflectance)
                for s in (store.reader(t.sequence).scan(t.frame) for t in targets[i : i + size])
            ],
        )


def predict_with_closed_forms(
    model: ScanCovarianceModel, raw: list, closed_forms: np.ndarray | None
) -> np.ndarray:
    """(B, 6, 6) the model's covariances of raw scans; a hybrid gets each scan's closed form at
    the ICP result, and a scan whose closed form is not finite gets NaN (counted invalid)."""
    if model.closed_form_input is None:
        return model.predict(raw)
    out = np.full((len(raw), 6, 6), np.nan)
    ok = np.flatnonzero(np.isfinite(closed_forms).all(axis=(1, 2)))
    if len(ok):
        out[ok] = model.predict([raw[i] for i in ok], closed_forms[ok])
    return out


def evaluate_model(
    store: CovarianceStore,
    reader_for: Callable[[str], object],
    cfg: NeucovConfig,
    models: Mapping[str, ScanCovarianceModel],
    segments_for: Callable[[str], Mapping[int, str]] | None = None,
    write: bool = True,
    train_config_hash: str | None = None,
) -> Table2:
    """Test-split KL and MAE of the models and baselines; returns rows and markdown.

    ``models`` maps a variant (pointnet2, cylinder3d, cylinder3d-pretrained, or any label) to a
    loaded model (the edge finds and loads them). ``segments_for(sequence)`` names each frame's
    segment of the drive (the simulator's tunnel, field, ...) for the per-segment breakdown.
    With ``write`` the predictions go to the store's predictions table.
    ``train_config_hash`` names the rows whose training split gives the mean and the calibrated
    closed-form baselines (default: cfg's own). Test rows generated under another split plan
    (more held-out sequences for models already trained) are scored against the baselines of
    the data those models trained on, never fitted on the test rows.
    """
    from neucov.generation import check_regime
    from neucov.learning import table2

    h, engine = cfg.result_hash(), engine_name(cfg.icp)
    root = store.uri("covariances")
    test, skipped = load_targets(store, "test", h, engine)
    # Only the check that every test scan reads: nothing needs to stay cached.
    scans = ScanStore(reader_for, lambda p, r: (p, r), max_bytes=0)
    test = scans.check(test, skipped)
    if not test:
        raise DataError(f"no test rows for config hash {h}, engine {engine}", path=root)
    h_train = train_config_hash or h
    train, _ = load_targets(store, "train", h_train, engine)
    if not train:
        raise DataError(f"no training rows for config hash {h_train} (mean baseline)", path=root)
    Y_gt = np.stack([t.Y for t in test])
    rows, files = [], []

    def predict(*nets: ScanCovarianceModel) -> list[np.ndarray]:
        """Each net's (B, 6, 6) covariances of the test scans, every batch read once for all."""
        # A hybrid's input is the closed form at the ICP result, never the one at ground truth.
        columns = [icp_closed_form(net.closed_form_input) for net in nets]
        forms = [None if c is None else closed_form(test, c) for c in columns]
        out: list[list[np.ndarray]] = [[] for _ in nets]
        # Raw float64 scans straight from the readers, a batch at a time: memory stays bounded
        # by the batch whatever the size of the test split.
        for start, raw in _raw_batches(scans, test, PREDICT_BATCH):
            for net, C, parts in zip(nets, forms, out, strict=True):
                parts.append(
                    predict_with_closed_forms(
                        net, raw, None if C is None else C[start : start + len(raw)]
                    )
                )
        return [np.concatenate(parts) for parts in out]

    for variant, model in models.items():
        check_regime(cfg.perturbation.regime, model.regime, f"model {model.uri}")
        label = LABELS.get(variant, variant)
        # The model's starting point beside it: what training changed is the difference.
        starting_point = [] if model.untrained is None else [model.untrained]
        Y_hat, *initial = predict(model, *starting_point)
        rows.append(
            row_for(
                label, "model", Y_hat, Y_gt, paper_kl=PAPER_KL.get(variant), model_uri=model.uri
            )
        )
        if write:
            files += write_predictions(store.uri("predictions"), test, Y_hat, model.uri, variant, h)
        for Y_init in initial:
            rows.append(row_for(untrained_label(label), "untrained", Y_init, Y_gt))
            if write:
                files += write_predictions(
                    store.uri("predictions"), test, Y_init, model.uri + UNTRAINED_SUFFIX,
                    untrained_label(variant), h,
                )  # fmt: skip
    mean = np.stack([t.Y for t in train]).mean(axis=0)
    rows.append(
        row_for(
            "mean covariance (train)", "baseline", np.broadcast_to(mean, Y_gt.shape).copy(), Y_gt
        )
    )
    for label, kind, column in CLOSED_FORM_ROWS:
        C = closed_form(test, column)
        if np.isfinite(C).all(axis=(1, 2)).any():
            rows.append(row_for(label, kind, C, Y_gt))
    rows += calibrated_closed_form_rows(train, test, cfg.train.kl_direction)
    # What the paper's direction gives a prediction of nothing (the floor alone): a method that
    # does not beat it there has learnt nothing that direction can see.
    rows.append(row_for("zero (the floor alone)", "reference", np.zeros_like(Y_gt), Y_gt))
    keys = [(t.sequence, t.frame) for t in test]
    Y_even, Y_odd = table2.trial_halves(
        store.uri("trials"), keys, h, engine, cfg.local_map.map_draws
    )
    if np.isfinite(Y_even).all(axis=(1, 2)).any():
        rows.append(row_for("noise reference (MC half vs half)", "reference", Y_even, Y_odd))
    eig = np.linalg.eigvalsh(0.5 * (Y_gt + Y_gt.transpose(0, 2, 1)))
    n_singular = int(np.sum(eig[:, 0] < SINGULAR_RATIO * eig[:, -1]))
    text = (
        f"Regime `{cfg.perturbation.regime}` (start sigma {list(cfg.perturbation.sigma_m)} m, "
        f"{list(cfg.perturbation.sigma_deg)} deg), split mode `{cfg.split.mode}`, "
        f"{len(test)} test scans.\n\n" + markdown_table(rows)
    )
    if segments_for is not None:
        by_sequence = {s: segments_for(s) for s in sorted({t.sequence for t in test})}
        segments = [by_sequence[t.sequence].get(t.frame) for t in test]
        for title, attribute in (
            ("Median KL (floored) per segment (scans)", "kl_per_scan"),
            ("Median KL(Y‖Ŷ) (floored) per segment (scans)", "kl_target_per_scan"),
        ):
            per_scan = {r.method: getattr(r, attribute) for r in rows}
            seg_text = table2.segment_markdown(
                {m: v for m, v in per_scan.items() if v is not None}, segments
            )
            if seg_text:
                text += f"\n\n{title}:\n\n" + seg_text
    text += (
        "\n\nKL is KL(N(0, Y_hat) || N(0, Y)), the paper's; KL(Y‖Ŷ) is KL(N(0, Y) || "
        "N(0, Y_hat)), up to a constant per scan the Gaussian log-loss of the target under the "
        "prediction, the proper score when a target is one draw (the deployment regime: "
        "neucov.learning.loss.directed_kl). 'floored' adds diag((1 mm)^2, (0.1 mrad)^2) to "
        "both sides, the loss's own regularisation. The noise reference compares two halves of "
        "each scan's Monte Carlo trials: the disagreement of two equally good estimates (in the "
        "deployment regime with one map draw both halves share the scan's error against its "
        "map, so it bounds the Monte Carlo noise, not what a prediction from the scan can "
        "reach; with several draws the halves are the even and the odd draws' trials)."
    )
    if n_singular:
        text += (
            f"\n\n{n_singular} of {len(Y_gt)} test targets are singular (smallest eigenvalue "
            f"< {SINGULAR_RATIO:g} x largest); every KL here is taken above the resolution "
            "floor diag((1 mm)^2, (0.1 mrad)^2) of neucov.learning.loss, for every method alike."
        )
    return Table2(rows, text, files, n_singular, tuple(keys))
