"""Plots of the Kalman filter evaluation, written as PNG files (matplotlib's Agg canvas).

Figures are built with matplotlib.figure.Figure and rendered with the Agg canvas directly, so no
global backend is selected and nothing opens a window; every function returns the path written.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from neucov.evaluation.report import label
from neucov.evaluation.sequence import SequenceEvaluation
from neucov.figures import (
    legend_outside,
    new_figure,
    nice_factor,
    plain_log_ticks,
    save_figure,
    strategy_styles,
)
from neucov.kalman.metrics import covariance_ellipse

#: Per-frame positions and errors written beside the plots (the data they are drawn from).
FRAMES_SUFFIX = "frames.parquet"


def _figure(width_in: float = 8.0, height_in: float = 6.0):
    return new_figure(width_in, height_in)


def _save(fig, path: str | Path) -> Path:
    return save_figure(fig, path, dpi=120)


def _ran(evaluation: SequenceEvaluation, strategies: Sequence[str] | None):
    return [
        r
        for r in evaluation.results
        if r.skipped is None and (strategies is None or r.strategy in strategies)
    ]


def track_errors_m(evaluation: SequenceEvaluation, poses: np.ndarray) -> np.ndarray:
    """(F, 2) along-track and cross-track (left positive) position errors, metres: the world
    error p_est - p_gt in the ground-truth LiDAR frame (x forward, y left)."""
    R = evaluation.T_gt[:, :3, :3]
    d = poses[:, :3, 3] - evaluation.T_gt[:, :3, 3]
    return np.einsum("fji,fj->fi", R, d)[:, :2]


def plot_trajectories(
    evaluation: SequenceEvaluation, path: str | Path, strategies: Sequence[str] | None = None
) -> Path:
    """Each strategy's trajectory as its deviation from the ground truth over time: along-track
    and cross-track error (cm), with the drive's top view beside them for orientation.
    Trajectories overlaid on a map of the drive would differ by less than a line width."""
    fig = _figure(12.0, 6.0)
    grid = fig.add_gridspec(2, 2, width_ratios=(3, 1))
    ax_a = fig.add_subplot(grid[0, 0])
    ax_c = fig.add_subplot(grid[1, 0], sharex=ax_a)
    ax_map = fig.add_subplot(grid[:, 1])
    t = evaluation.times_s - evaluation.times_s[0]
    ran = _ran(evaluation, strategies)
    styles = strategy_styles(r.strategy for r in ran)
    for r in ran:
        e = 100.0 * track_errors_m(evaluation, r.poses)
        colour, style = styles[r.strategy]
        ax_a.plot(t, e[:, 0], ls=style, lw=1.1, color=colour, label=label(r.strategy))
        ax_c.plot(t, e[:, 1], ls=style, lw=1.1, color=colour)
    for ax, name in ((ax_a, "along-track"), (ax_c, "cross-track (left +)")):
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(f"{name} error (cm)")
        ax.grid(True, alpha=0.3)
    ax_c.set_xlabel("time (s)")
    ax_a.set_title(f"sequence {evaluation.sequence}: deviation from the ground truth")
    gt = evaluation.T_gt[:, :3, 3]
    ax_map.plot(gt[:, 0], gt[:, 1], "k-", lw=1.5)
    ax_map.plot(gt[0, 0], gt[0, 1], "ko", ms=5, label="start")
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_xlabel("x (m)")
    ax_map.set_ylabel("y (m)")
    ax_map.set_title("the drive (top view)")
    handles, labels = ax_a.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=3, fontsize="small")
    return _save(fig, path)


def plot_position_errors(
    evaluation: SequenceEvaluation, path: str | Path, strategies: Sequence[str] | None = None
) -> Path:
    """Position error |p_est - p_gt| (centimetres, log scale) of each strategy over time
    (seconds)."""
    fig = _figure(10.0, 4.5)
    ax = fig.add_subplot()
    t = evaluation.times_s - evaluation.times_s[0]
    gt = evaluation.T_gt[:, :3, 3]
    ran = _ran(evaluation, strategies)
    styles = strategy_styles(r.strategy for r in ran)
    for r in ran:
        # Floored at 1 micrometre so the log axis can show an exact estimate.
        err = np.maximum(np.linalg.norm(r.poses[:, :3, 3] - gt, axis=1), 1e-6)
        colour, style = styles[r.strategy]
        ax.plot(t, 100.0 * err, ls=style, lw=1.2, color=colour, label=label(r.strategy))
    ax.set_yscale("log")
    plain_log_ticks(ax.yaxis)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (cm, log scale)")
    ax.grid(True, which="both", alpha=0.25)
    ax.set_title(f"sequence {evaluation.sequence}: position error per strategy")
    legend_outside(ax)
    return _save(fig, path)


def world_xy_covariances(evaluation: SequenceEvaluation, strategy: str) -> np.ndarray:
    """(F, 2, 2) x-y blocks of a strategy's measurement covariances in the world frame.

    The translation part u of the right perturbation T_true Exp(u, omega) is in the LiDAR frame;
    to first order the world position error is R_world_velo u, so the block is (R C_uu R^T)[:2,
    :2] with R the ground-truth rotation. NaN where the frame had no measurement.
    """
    C = evaluation.result(strategy).measurement_covariances
    R = evaluation.T_gt[:, :3, :3]
    return (R @ C[:, :3, :3] @ np.swapaxes(R, 1, 2))[:, :2, :2]


def plot_covariance_ellipses(
    evaluation: SequenceEvaluation,
    path: str | Path,
    strategy: str,
    n_sigma: float = 2.0,
    scale: float | None = None,
    every: int | None = None,
) -> Path:
    """x-y n-sigma ellipses of a strategy's measurement covariances along the path (top view).

    Parameters
    ----------
    strategy : whose measurement covariances to draw.
    n_sigma : ellipse size in standard deviations.
    scale : magnification of the ellipses (they are centimetres on a path of hundreds of
        metres); default: a round factor (1, 2 or 5 x 10^k) that makes the 90th percentile of
        the semi-axes about 45% of the spacing of the drawn frames, so neighbours rarely touch.
    every : draw every n-th frame (default: about 40 ellipses along the drive).
    """
    C_xy = world_xy_covariances(evaluation, strategy)
    gt = evaluation.T_gt[:, :3, 3]
    ok = np.flatnonzero(np.isfinite(C_xy).all(axis=(1, 2)))
    ok = ok[:: every or max(1, len(ok) // 40)]
    if scale is None:
        semi = [n_sigma * np.sqrt(max(np.linalg.eigvalsh(C_xy[k]).max(), 0.0)) for k in ok]
        gaps = np.linalg.norm(np.diff(gt[ok, :2], axis=0), axis=1)
        spacing = float(np.median(gaps)) if len(gaps) else 1.0
        typical = float(np.percentile(semi, 90)) if semi else 0.0
        scale = nice_factor(0.45 * spacing / typical) if typical > 0 else 1.0
    colour = strategy_styles([strategy])[strategy][0]
    fig = _figure()
    ax = fig.add_subplot()
    ax.plot(gt[:, 0], gt[:, 1], "k-", lw=1, alpha=0.5, label="ground truth")
    for k in ok:
        e = gt[k, :2] + scale * covariance_ellipse(C_xy[k], n_sigma)
        ax.plot(e[:, 0], e[:, 1], "-", lw=1.0, color=colour)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"sequence {evaluation.sequence}: {label(strategy)},\n"
        f"{n_sigma:g}-sigma x-y ellipses, magnified x{scale:g}"
    )
    return _save(fig, path)


def frame_errors(evaluation: SequenceEvaluation) -> list[dict]:
    """Rows (one per frame and strategy that ran, plus ``ground_truth``): sequence, seed,
    frame, time_s (from the first frame), the world position x_m, y_m, z_m and the position
    error error_m (metres; 0 for the ground truth)."""
    t = evaluation.times_s - evaluation.times_s[0]
    gt = evaluation.T_gt[:, :3, 3]
    tracks = [("ground_truth", gt)] + [
        (r.strategy, r.poses[:, :3, 3]) for r in _ran(evaluation, None)
    ]
    return [
        {
            "sequence": evaluation.sequence,
            "seed": int(evaluation.seed),
            "strategy": name,
            "frame": int(f),
            "time_s": float(t[k]),
            "x_m": float(p[k, 0]),
            "y_m": float(p[k, 1]),
            "z_m": float(p[k, 2]),
            "error_m": float(np.linalg.norm(p[k] - gt[k])),
        }
        for name, p in tracks
        for k, f in enumerate(evaluation.frames)
    ]


def write_frame_errors(evaluation: SequenceEvaluation, path: str | Path) -> Path:
    """:func:`frame_errors` as a Parquet file (written beside its name, then moved there)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(pa.Table.from_pylist(frame_errors(evaluation)), tmp)
    tmp.replace(path)
    return path


def plot_evaluation(
    evaluation: SequenceEvaluation, folder: str | Path, stem: str | None = None
) -> list[Path]:
    """All plots of one sequence into `folder`: trajectories, errors, ellipses per strategy;
    returns the plots. The per-frame positions and errors they are drawn from are written
    beside them too (``<stem>-frames.parquet``, :func:`write_frame_errors`), the input of the
    report's error-over-time figure (neucov.evaluation.report_figures)."""
    folder = Path(folder)
    stem = stem or f"kf-{evaluation.sequence}"
    write_frame_errors(evaluation, folder / f"{stem}-{FRAMES_SUFFIX}")
    paths = [
        plot_trajectories(evaluation, folder / f"{stem}-trajectories.png"),
        plot_position_errors(evaluation, folder / f"{stem}-position-error.png"),
    ]
    for r in _ran(evaluation, None):
        if r.strategy != "icp_only":
            paths.append(
                plot_covariance_ellipses(
                    evaluation, folder / f"{stem}-ellipses-{r.strategy}.png", r.strategy
                )
            )
    return paths
