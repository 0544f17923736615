"""`evaluate_model`: learned models against the baselines on the test split, as the paper's
Table 2, and their predictions written to the predictions table.

Rows: every model given (or found in MLflow: the best run by validation KL per variant,
PointNet++, Cylinder3D, Cylinder3D pretrained), with the paper's KL beside it for reference,
and the baselines a learned model must beat: the training set's mean covariance and the
closed-form Hessian and Censi estimates stored in the covariances table. A closed-form estimate
that is singular for a scan (degenerate geometry) cannot enter the KL; such scans are counted.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from neucov import tables
from neucov.config import NeucovConfig
from neucov.errors import DataError
from neucov.learning.loss import gaussian_kl, mae_axis, mae_upper
from neucov.learning.trainset import ScanStore, Target, load_targets

SINGULAR_RATIO = 1e-12
PAPER_KL = {"pointnet2": 7.435, "cylinder3d": 6.612, "cylinder3d-pretrained": 6.173}
LABELS = {
    "pointnet2": "PointNet++",
    "cylinder3d": "Cylinder3D",
    "cylinder3d-pretrained": "Cylinder3D pretrained",
}


@dataclass(frozen=True)
class Table2Row:
    """One method on the test split (KL and MAE as in `neucov.learning.loss`)."""

    method: str
    kind: str  # "model", "baseline" or "reference"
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


@dataclass(frozen=True)
class Evaluation:
    """Table 2 as rows and markdown; ``n_singular_targets`` counts test targets whose smallest
    eigenvalue is below 1e-12 of their largest (the KL of every method is then set by the
    loss's jitter, not by the prediction)."""

    rows: list[Table2Row]
    markdown: str
    prediction_files: list[Path]
    n_singular_targets: int = 0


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


def closed_form(covariances_root: Path, targets: list[Target], column: str) -> np.ndarray:
    """(B, 6, 6) the table's ``column`` (cov_hessian, cov_censi) for the given rows."""
    from neucov.sql import connect

    con = connect({"covariances": covariances_root})
    keys = {(t.sequence, t.frame) for t in targets}
    found = {
        (seq, int(frame)): np.asarray(c, dtype=np.float64).reshape(6, 6)
        for seq, frame, c in con.execute(
            f"SELECT sequence, frame, {column} FROM covariances WHERE split = 'test'"
        ).fetchall()
        if (seq, int(frame)) in keys and c is not None
    }
    nan = np.full((6, 6), np.nan)
    return np.stack([found.get((t.sequence, t.frame), nan) for t in targets])


def markdown_table(rows: list[Table2Row]) -> str:
    """The paper's Table 2 layout, baselines below the models, the paper's KL on the side."""

    def f(v: float | None) -> str:
        return "" if v is None else ("nan" if v != v else f"{v:.4g}")

    lines = [
        "| method | KL median | KL mean | bare KL median | bare KL mean | MAE | MAE x | MAE y "
        "| MAE yaw | scans (invalid) | paper KL |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.method} | {f(r.kl_median)} | {f(r.kl)} | {f(r.kl_bare_median)} "
            f"| {f(r.kl_bare_mean)} | {f(r.mae)} | {f(r.mae_x)} | {f(r.mae_y)} | "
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


def find_models(catalog, cfg: NeucovConfig) -> dict[str, str]:
    """variant -> model URI of the run with the best validation KL per variant, among the runs
    of the covariance experiment trained on this configuration's data."""
    import mlflow

    from neucov.flows import tracking

    tracking.use_catalog(catalog)
    exp = mlflow.get_experiment_by_name(tracking.EXPERIMENT)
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
        kl = r.data.metrics.get(tracking.BEST_METRIC)
        if variant and uri and kl is not None and kl < best.get(variant, (np.inf, ""))[0]:
            best[variant] = (kl, uri)
    return {v: best[v][1] for v in PAPER_KL if v in best}


#: Scans read and predicted at once by `evaluate_model`.
PREDICT_BATCH = 64


def _raw_batches(store: ScanStore, targets: list[Target], size: int):
    for i in range(0, len(targets), size):
        yield [
            (s.points_velo, s.reflectance)
            for s in (store.reader(t.sequence).scan(t.frame) for t in targets[i : i + size])
        ]


def evaluate_model(
    catalog,
    cfg: NeucovConfig,
    model_uris: dict[str, str] | None = None,
    dataset: str = "sim",
    write: bool = True,
) -> Evaluation:
    """Test-split KL and MAE of the models and baselines; returns rows and markdown.

    ``model_uris`` maps a variant (pointnet2, cylinder3d, cylinder3d-pretrained, or any label)
    to an MLflow model URI; by default the best run of each variant is looked up.
    """
    import mlflow

    from neucov.flows import tracking
    from neucov.flows.mlflow_model import scans_frame

    root = catalog.table_uri("covariances")
    h, engine = cfg.result_hash(), cfg.icp.engine
    test, skipped = load_targets(root, "test", h, engine)
    # Only the check that every test scan reads: nothing needs to stay cached.
    store = ScanStore(lambda s: catalog.open_sequence(dataset, s), lambda p, r: (p, r), max_bytes=0)
    test = store.check(test, skipped)
    if not test:
        raise DataError(f"no test rows for config hash {h}, engine {engine}", path=root)
    train, _ = load_targets(root, "train", h, engine)
    if not train:
        raise DataError(f"no training rows for config hash {h} (mean baseline)", path=root)
    Y_gt = np.stack([t.Y for t in test])
    rows, files = [], []
    tracking.use_catalog(catalog)
    from neucov.generation.regime import check_regime
    from neucov.learning.predictor import model_regime

    for variant, uri in (
        model_uris if model_uris is not None else find_models(catalog, cfg)
    ).items():
        check_regime(cfg.perturbation.regime, model_regime(uri), f"model {uri}")
        model = mlflow.pyfunc.load_model(uri)
        Y_hat = np.concatenate(
            [
                # Raw float64 scans straight from the readers, a batch at a time: memory stays
                # bounded by the batch whatever the size of the test split.
                np.asarray(model.predict(scans_frame(raw))).reshape(-1, 6, 6)
                for raw in _raw_batches(store, test, PREDICT_BATCH)
            ]
        )
        rows.append(
            row_for(
                LABELS.get(variant, variant),
                "model",
                Y_hat,
                Y_gt,
                paper_kl=PAPER_KL.get(variant),
                model_uri=uri,
            )
        )
        if write:
            files += write_predictions(
                catalog.table_uri("predictions"), test, Y_hat, uri, variant, h
            )
    mean = np.stack([t.Y for t in train]).mean(axis=0)
    rows.append(
        row_for(
            "mean covariance (train)", "baseline", np.broadcast_to(mean, Y_gt.shape).copy(), Y_gt
        )
    )
    rows.append(
        row_for("Hessian (closed form)", "baseline", closed_form(root, test, "cov_hessian"), Y_gt)
    )
    rows.append(
        row_for("Censi (closed form)", "baseline", closed_form(root, test, "cov_censi"), Y_gt)
    )
    from neucov.learning import table2

    keys = [(t.sequence, t.frame) for t in test]
    Y_even, Y_odd = table2.trial_halves(catalog.table_uri("trials"), keys, h, engine)
    if np.isfinite(Y_even).all(axis=(1, 2)).any():
        rows.append(row_for("noise reference (MC half vs half)", "reference", Y_even, Y_odd))
    eig = np.linalg.eigvalsh(0.5 * (Y_gt + Y_gt.transpose(0, 2, 1)))
    n_singular = int(np.sum(eig[:, 0] < SINGULAR_RATIO * eig[:, -1]))
    text = (
        f"Regime `{cfg.perturbation.regime}` (start sigma {list(cfg.perturbation.sigma_m)} m, "
        f"{list(cfg.perturbation.sigma_deg)} deg), split mode `{cfg.split.mode}`, "
        f"{len(test)} test scans.\n\n" + markdown_table(rows)
    )
    segments = [table2.frame_segments(catalog.path(dataset), t.sequence).get(t.frame) for t in test]
    seg_text = table2.segment_markdown(
        {r.method: r.kl_per_scan for r in rows if r.kl_per_scan is not None}, segments
    )
    if seg_text:
        text += "\n\nMedian KL (floored) per segment (scans):\n\n" + seg_text
    text += (
        "\n\nKL is KL(N(0, Y_hat) || N(0, Y)); 'floored' adds diag((1 mm)^2, (0.1 mrad)^2) to "
        "both sides, the loss's own regularisation. The noise reference compares two halves of "
        "each scan's Monte Carlo trials: the disagreement of two equally good estimates."
    )
    if n_singular:
        text += (
            f"\n\n{n_singular} of {len(Y_gt)} test targets are singular (smallest eigenvalue "
            f"< {SINGULAR_RATIO:g} x largest); every KL here is taken above the resolution "
            "floor diag((1 mm)^2, (0.1 mrad)^2) of neucov.learning.loss, for every method alike."
        )
    return Evaluation(rows, text, files, n_singular)
