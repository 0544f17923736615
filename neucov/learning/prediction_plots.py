"""Figures logged with a training run: predicted against ground-truth variance per axis (log
scale), and scans seen from above with their x-y covariance ellipses (2 sigma)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from neucov.figures import save_figure
from neucov.kalman.metrics import covariance_ellipse

AXIS_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
AXIS_UNITS = ("m^2", "m^2", "m^2", "rad^2", "rad^2", "rad^2")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_variances(Y_hat: np.ndarray, Y_gt: np.ndarray, path: Path, title: str = "") -> Path:
    """Six log-log scatter plots of Y_hat[a, a] against Y_gt[a, a]; (B, 6, 6) inputs."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(12, 7.5))
    for a, ax in enumerate(axes.ravel()):
        gt, pred = Y_gt[:, a, a], Y_hat[:, a, a]
        ax.loglog(gt, pred, ".", alpha=0.7)
        lo = max(min(gt.min(), pred.min()), 1e-16)
        hi = max(gt.max(), pred.max())
        ax.loglog([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_xlabel(f"ground truth var {AXIS_NAMES[a]} [{AXIS_UNITS[a]}]")
        ax.set_ylabel("predicted")
    fig.suptitle(title or "predicted vs ground-truth variance")
    fig.tight_layout()
    saved = save_figure(fig, path)
    plt.close(fig)
    return saved


def plot_scan_ellipses(
    scans: Sequence[np.ndarray],
    Y_hat: np.ndarray,
    Y_gt: np.ndarray,
    labels: Sequence[str],
    path: Path,
) -> Path:
    """Each scan (N, 3) from above (x-y, LiDAR frame) with the 2-sigma x-y ellipses of the
    prediction and the ground truth, drawn at the sensor and magnified to be visible."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(scans), figsize=(5 * len(scans), 5), squeeze=False)
    for ax, pts, yh, yg, label in zip(axes[0], scans, Y_hat, Y_gt, labels, strict=True):
        ax.plot(pts[:, 0], pts[:, 1], ",", color="0.5")
        eg, eh = covariance_ellipse(yg[:2, :2], n=100), covariance_ellipse(yh[:2, :2], n=100)
        extent = max(np.abs(eg).max(), np.abs(eh).max(), 1e-9)
        gain = 10.0 / extent
        ax.plot(gain * eg[:, 0], gain * eg[:, 1], "g-", label="ground truth (2 sigma)")
        ax.plot(gain * eh[:, 0], gain * eh[:, 1], "r-", label="predicted (2 sigma)")
        ax.set_aspect("equal")
        ax.set_title(f"{label}: ellipses x{gain:.3g}")
        ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    saved = save_figure(fig, path)
    plt.close(fig)
    return saved
