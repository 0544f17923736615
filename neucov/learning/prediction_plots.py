"""Figures logged with a training run: predicted against ground-truth variance per axis (log
scale), and scans seen from above with their x-y covariance ellipses (2 sigma).

The Monte Carlo covariance is drawn in neucov.figures.REFERENCE_STYLE and the prediction in the
``predicted`` strategy's style, as in every other figure of the project.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from neucov.figures import REFERENCE_STYLE, STRATEGY_STYLES, legend_outside, new_figure, save_figure
from neucov.kalman.metrics import covariance_ellipse

AXIS_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
AXIS_UNITS = ("m^2", "m^2", "m^2", "rad^2", "rad^2", "rad^2")


def plot_variances(Y_hat: np.ndarray, Y_gt: np.ndarray, path: Path, title: str = "") -> Path:
    """Six log-log scatter plots of Y_hat[a, a] against Y_gt[a, a]; (B, 6, 6) inputs. Points on
    the dashed diagonal are exact; above it the prediction is too wide."""
    from matplotlib.ticker import NullFormatter

    fig = new_figure(12.0, 7.5)
    colour = STRATEGY_STYLES["predicted"][0]
    for a, ax in enumerate(fig.subplots(2, 3).ravel()):
        gt, pred = Y_gt[:, a, a], Y_hat[:, a, a]
        ax.loglog(gt, pred, ".", alpha=0.7, color=colour)
        lo = max(min(gt.min(), pred.min()), 1e-16)
        hi = max(gt.max(), pred.max())
        ax.loglog([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set_title(AXIS_NAMES[a])
        ax.set_xlabel(f"Monte Carlo variance [{AXIS_UNITS[a]}]")
        ax.set_ylabel(f"predicted variance [{AXIS_UNITS[a]}]")
        ax.grid(True, which="major", alpha=0.3)
        # Minor tick labels of a short log range overlap one another.
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
    fig.suptitle(title or "predicted vs Monte Carlo variance (dashed: equal)")
    return save_figure(fig, path)


def plot_scan_ellipses(
    scans: Sequence[np.ndarray],
    Y_hat: np.ndarray,
    Y_gt: np.ndarray,
    labels: Sequence[str],
    path: Path,
) -> Path:
    """Each scan (N, 3) from above (x-y, LiDAR frame) with the 2-sigma x-y ellipses of the
    prediction and the Monte Carlo covariance, drawn at the sensor and magnified to be visible
    (the factor is in each panel's title)."""
    fig = new_figure(4.5 * len(scans) + 2.5, 4.8)
    axes = fig.subplots(1, len(scans), squeeze=False)[0]
    mc_colour, mc_style = REFERENCE_STYLE
    pred_colour, pred_style = STRATEGY_STYLES["predicted"]
    for ax, pts, yh, yg, label in zip(axes, scans, Y_hat, Y_gt, labels, strict=True):
        ax.plot(pts[:, 0], pts[:, 1], ",", color="0.6")
        eg, eh = covariance_ellipse(yg[:2, :2], n=100), covariance_ellipse(yh[:2, :2], n=100)
        extent = max(np.abs(eg).max(), np.abs(eh).max(), 1e-9)
        gain = 10.0 / extent
        ax.plot(gain * eg[:, 0], gain * eg[:, 1], color=mc_colour, ls=mc_style, lw=1.5,
                label="Monte Carlo (2 sigma)")  # fmt: skip
        ax.plot(gain * eh[:, 0], gain * eh[:, 1], color=pred_colour, ls=pred_style, lw=1.5,
                label="predicted (2 sigma)")  # fmt: skip
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{label}: ellipses x{gain:.3g}")
    legend_outside(axes[-1])
    return save_figure(fig, path)
