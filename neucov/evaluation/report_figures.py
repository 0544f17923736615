"""The report's figures, drawn from the tables (and the per-frame errors the Kalman stage writes
beside its plots). Every strategy has the colour and line style of neucov.figures.STRATEGY_STYLES.

- covariance_along_drive.png: the Monte Carlo 3-sigma of x, y (cm) and yaw (deg) per frame of
  one drive, with a model's prediction on the test frames;
- ellipses_on_map.png: predicted and Monte Carlo 3-sigma x-y ellipses at the test scan positions
  (every k-th when there are more than MAX_ELLIPSES) over a top view of the drive (scans in the
  world frame), magnified by a stated factor;
- error_over_time.png: each strategy's position error per frame of one drive;
- ade_by_strategy.png: each strategy's mean ADE over the drives with its 95% interval;
- kl_by_method.png: the spread of KL(Y||Y_hat) over the test scans per Table 2 method (a mean
  is set by a few scans; the boxes show how).

A figure that lacks its data is not drawn; its note in the returned mapping says why.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from neucov.errors import NeucovError
from neucov.evaluation.report import label
from neucov.evaluation.strategies import canonical
from neucov.figures import (
    REFERENCE_STYLE,
    legend_outside,
    new_figure,
    nice_factor,
    plain_log_ticks,
    save_figure,
    strategy_styles,
)
from neucov.kalman.metrics import covariance_ellipse

N_SIGMA = 3.0
#: At most about this many scan positions get ellipses on the map (every k-th test scan).
MAX_ELLIPSES = 40
KL_FLOOR = 1e-3
_CM, _DEG = 100.0, 180.0 / math.pi
_AXES = (("x", 0, _CM, "tab:blue"), ("y", 1, _CM, "tab:orange"), ("yaw", 5, _DEG, "tab:green"))
DPI = 110


def _save(fig, path: Path) -> Path:
    return save_figure(fig, path, dpi=DPI)


def _sigma3(Y: np.ndarray, axis: int, scale: float) -> np.ndarray:
    return N_SIGMA * np.sqrt(np.clip(Y[..., axis, axis], 0.0, None)) * scale


def plot_covariance_along_drive(
    frames: np.ndarray,
    Y: np.ndarray,
    test: np.ndarray,
    path: Path,
    title: str,
    predicted: tuple[str, np.ndarray] | None = None,
) -> Path:
    """Monte Carlo 3-sigma of x, y (cm) and yaw (deg) over the frames of a drive.

    frames : (F,) frame numbers; Y : (F, 6, 6) Monte Carlo covariances; test : (F,) bool, the
    test frames (shaded); predicted : (label, (F, 6, 6)) a model's covariances (NaN where it has
    none), drawn as markers.
    """
    fig = new_figure(10.0, 5.5)
    ax_t, ax_r = fig.subplots(2, 1, sharex=True)
    for name, axis, scale, colour in _AXES:
        ax = ax_r if name == "yaw" else ax_t
        ax.semilogy(frames, _sigma3(Y, axis, scale), "-", color=colour, lw=1.4,
                    label=f"{name}, Monte Carlo")  # fmt: skip
        if predicted is not None:
            ok = np.isfinite(predicted[1][:, axis, axis])
            ax.semilogy(frames[ok], _sigma3(predicted[1][ok], axis, scale), "o", mfc="none",
                        color=colour, label=f"{name}, {predicted[0]}")  # fmt: skip
    shade = test.any() and not test.all()
    for ax in (ax_t, ax_r):
        plain_log_ticks(ax.yaxis)
        for f in frames[test] if shade else ():
            ax.axvspan(f - 0.5, f + 0.5, color="0.85", lw=0, zorder=0)
        ax.grid(True, which="major", alpha=0.3)
        legend_outside(ax)
    ax_t.set_ylabel("3 sigma (cm)")
    ax_r.set_ylabel("3 sigma (deg)")
    ax_r.set_xlabel(
        "frame (grey: test frames)"
        if shade
        else f"frame ({'all' if test.all() else 'no'} test frames)"
    )
    ax_t.set_title(title)
    return _save(fig, path)


def world_xy(T_world_velo: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """(F, 2, 2) world x-y blocks of LiDAR-frame covariances: (R Y_uu R^T)[:2, :2], the first
    order world position error of the right perturbation T Exp(u, omega)."""
    R = T_world_velo[:, :3, :3]
    return (R @ Y[:, :3, :3] @ np.swapaxes(R, 1, 2))[:, :2, :2]


def plot_ellipses_on_map(
    T_world_velo: np.ndarray,
    Y_mc: np.ndarray,
    path: Path,
    title: str,
    predicted: tuple[str, np.ndarray] | None = None,
    map_xy: np.ndarray | None = None,
    path_xy: np.ndarray | None = None,
) -> tuple[Path, float]:
    """3-sigma x-y ellipses of the Monte Carlo (and predicted) covariances at the scan
    positions, over the map points (M, 2) and the drive's path (P, 2); returns the path and the
    magnification (the 90th percentile of the Monte Carlo semi-axes becomes about 40% of the
    median spacing of the positions)."""
    centres = T_world_velo[:, :2, 3]
    C_mc = world_xy(T_world_velo, Y_mc)
    C_pred = None if predicted is None else world_xy(T_world_velo, predicted[1])
    # The 90th percentile, not the largest: one wide scan must not shrink all the others.
    semi = [float(N_SIGMA * np.sqrt(max(np.linalg.eigvalsh(C).max(), 0.0))) for C in C_mc]
    largest = float(np.percentile(semi, 90))
    gaps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    spacing = float(np.median(gaps)) if len(gaps) else 1.0
    factor = nice_factor(0.4 * spacing / largest) if largest > 0 else 1.0
    fig = new_figure(10.0, 7.0)
    ax = fig.add_subplot()
    if map_xy is not None and len(map_xy):
        ax.plot(map_xy[:, 0], map_xy[:, 1], ".", ms=1.0, color="0.7", label="map (scans)")
    if path_xy is not None:
        ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color="0.4", lw=0.8, label="drive")
    colour, style = REFERENCE_STYLE
    pc, ps = strategy_styles(["predicted"])["predicted"]
    for k, c in enumerate(centres):
        e = c + factor * covariance_ellipse(C_mc[k], N_SIGMA)
        ax.plot(e[:, 0], e[:, 1], color=colour, ls=style, lw=1.2,
                label="Monte Carlo" if k == 0 else None)  # fmt: skip
        if C_pred is not None and np.isfinite(C_pred[k]).all():
            e = c + factor * covariance_ellipse(C_pred[k], N_SIGMA)
            ax.plot(e[:, 0], e[:, 1], color=pc, ls="--", lw=1.2,
                    label=predicted[0] if k == 0 else None)  # fmt: skip
    ax.plot(centres[:, 0], centres[:, 1], "k+", ms=3, label="test scan positions")
    pad = 0.15 * max(float(np.ptp(centres, axis=0).max()), spacing, 1.0)
    ax.set_xlim(centres[:, 0].min() - pad, centres[:, 0].max() + pad)
    ax.set_ylim(centres[:, 1].min() - pad, centres[:, 1].max() + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world y (m)")
    ax.set_title(f"{title}\n{N_SIGMA:g}-sigma x-y ellipses, magnified x{factor:g}")
    legend_outside(ax)
    return _save(fig, path), factor


def plot_error_over_time(
    series: Mapping[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str
) -> Path:
    """Position error (cm, log scale) over time (s) per strategy: strategy -> (t_s, error_m)."""
    styles = strategy_styles(series)
    fig = new_figure(10.0, 5.0 + 0.2 * math.ceil(len(series) / 2))
    ax = fig.add_subplot()
    for s, (t, err) in series.items():
        colour, style = styles[s]
        # Floored at 1 micrometre so the log axis can show an exact estimate.
        ax.semilogy(t, np.maximum(err, 1e-6) * _CM, color=colour, ls=style, lw=1.3,
                    label=label(s))  # fmt: skip
    plain_log_ticks(ax.yaxis)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (cm, log scale)")
    ax.grid(True, which="both", alpha=0.25)
    ax.set_title(title)
    legend_outside(ax, "below")
    return _save(fig, path)


def plot_ade_by_strategy(t3: Mapping[str, Any], path: Path) -> Path:
    """Mean ADE (cm) per strategy with its 95% interval, one row per strategy."""
    entries = list(t3["strategies"].items())
    styles = strategy_styles(s for s, _ in entries)
    fig = new_figure(9.0, 0.45 * len(entries) + 1.5)
    ax = fig.add_subplot()
    for i, (s, e) in enumerate(entries):
        mean, lo, hi = (e["ade_m"][k] * _CM for k in ("mean", "ci95_low", "ci95_high"))
        err = None if not math.isfinite(lo) else [[mean - lo], [hi - mean]]
        colour, style = styles[s]
        bars = ax.errorbar(mean, i, xerr=err, fmt="o", color=colour, capsize=4)
        if bars[2]:
            bars[2][0].set_linestyle(style)
    if "fixed" in t3["strategies"]:
        ref = t3["strategies"]["fixed"]["ade_m"]["mean"] * _CM
        ax.axvline(ref, color="0.5", lw=0.8, ls="--", zorder=0)
    ax.set_yticks(range(len(entries)), [e["label"] for _, e in entries])
    ax.invert_yaxis()
    ax.set_xlabel("ADE over the drives (cm), mean and 95% t-interval (dashed: fixed)")
    ax.grid(True, axis="x", alpha=0.3)
    ax.set_title(f"Table 3: ADE per strategy ({len(t3['drives'])} drives)")
    return _save(fig, path)


def plot_kl_by_method(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Box plot (log scale) of each Table 2 method's per-scan KL(Y||Y_hat): box the quartiles,
    whiskers the 5th and 95th percentiles, the line the median, the triangle the mean."""
    data = [(r["method"], np.asarray(r["kl_target_per_scan"], dtype=np.float64)) for r in rows]
    # A KL below 1e-3 is agreement; drawn at 1e-3 so the axis is not stretched by the zeros.
    data = [(m, np.maximum(v[np.isfinite(v)], KL_FLOOR)) for m, v in data]
    data = [(m, v) for m, v in data if len(v)]
    fig = new_figure(10.0, 0.42 * len(data) + 1.6)
    ax = fig.add_subplot()
    ax.boxplot([v for _, v in data], orientation="horizontal", whis=(5, 95), showmeans=True,
               showfliers=False, tick_labels=[m for m, _ in data])  # fmt: skip
    ax.set_xscale("log")
    plain_log_ticks(ax.xaxis, minor=False)
    ax.invert_yaxis()
    ax.grid(True, axis="x", which="major", alpha=0.3)
    ax.set_xlabel(
        f"KL(Y‖Ŷ) per test scan (log scale, below {KL_FLOOR:g} drawn at it; triangle: mean)"
    )
    ax.set_title("Table 2: KL over the test scans per method")
    return _save(fig, path)


# -- from the tables --------------------------------------------------------------------------


def _drive(t3: Mapping[str, Any], keys: Sequence[tuple[str, int]]) -> tuple[str | None, int]:
    if t3["drives"]:
        seq, seed = t3["drives"][0]
        return str(seq), int(seed)
    return (keys[0][0], 0) if keys else (None, 0)


def frame_series(frames_root: Path | None, kf_hash: str | None, sequence: str, seed: int):
    """strategy -> (t_s, error_m) of one drive from the per-frame files of an evaluation."""
    import pyarrow.parquet as pq

    from neucov.evaluation.trajectory_plots import FRAMES_SUFFIX

    if frames_root is None or kf_hash is None:
        return {}
    files = sorted((Path(frames_root) / kf_hash).glob(f"**/kf-{sequence}-{FRAMES_SUFFIX}"))
    rows = [r for f in files for r in pq.read_table(f).to_pylist() if int(r["seed"]) == seed]
    out: dict[str, tuple[list, list]] = {}
    for r in sorted(rows, key=lambda r: r["frame"]):
        if r["strategy"] != "ground_truth":
            t, e = out.setdefault(canonical(r["strategy"]), ([], []))
            t.append(r["time_s"])
            e.append(r["error_m"])
    from neucov.evaluation.report import _rank

    return {s: (np.asarray(out[s][0]), np.asarray(out[s][1])) for s in sorted(out, key=_rank)}


def _map_points(reader, frames: Sequence[int], n_scans: int = 12, n_points: int = 40000):
    picks = list(frames)[:: max(1, len(frames) // n_scans)]
    rng = np.random.default_rng(0)
    chunks = []
    for f in picks:
        p = reader.scan(f).points_velo
        p = p[rng.choice(len(p), min(len(p), n_points // len(picks)), replace=False)]
        T = reader.pose(f)
        chunks.append((p @ T[:3, :3].T + T[:3, 3])[:, :2])
    return np.concatenate(chunks) if chunks else None


def write_figures(
    out_dir: Path,
    store,
    sources,
    keys: Sequence[tuple[str, int]],
    Y_gt: np.ndarray,
    predictions: Mapping[str, np.ndarray],
    t3: Mapping[str, Any],
    kf_hash: str | None,
) -> dict[str, Any]:
    """Draw the figures of one report; returns name -> path, and name_note -> why when a
    figure could not be drawn or what it shows."""
    out: dict[str, Any] = {}
    seq, seed = _drive(t3, keys)
    model = next(iter(predictions.items()), None)
    if seq is None:
        return {"covariance_along_drive_note": "no test scans"}
    rows = store.rows(sources.config_hash, sources.engine, sequence=seq)
    if not rows:
        out["covariance_along_drive_note"] = f"no covariance rows on sequence {seq}"
        rows = None
    if rows is not None:
        out.update(_covariance_figures(out_dir, sources, rows, seq, keys, Y_gt, model))
    if t3["strategies"] or kf_hash:
        out.update(_kalman_figures(out_dir, sources, t3, kf_hash, seq, seed))
    return out


def _covariance_figures(out_dir, sources, rows, seq, keys, Y_gt, model) -> dict[str, Any]:
    out: dict[str, Any] = {}
    frames = np.array([r.frame for r in rows])
    Y = np.stack([r.Y for r in rows])
    test = np.array([r.split == "test" for r in rows])
    pred = None
    if model is not None:
        index = {k: i for i, k in enumerate(keys)}
        P = np.full_like(Y, np.nan)
        for j, f in enumerate(frames):
            i = index.get((seq, int(f)))
            if i is not None:
                P[j] = model[1][i]
        pred = (model[0], P)
    out["covariance_along_drive"] = plot_covariance_along_drive(
        frames, Y, test, out_dir / "covariance_along_drive.png",
        f"sequence {seq}: Monte Carlo covariance along the drive", pred,
    )  # fmt: skip
    reader, why = None, "no dataset reader: poses unknown"
    if sources.reader_for is not None:
        try:
            reader = sources.reader_for(seq)
        except NeucovError as exc:  # the tables outlive the dataset: draw what they hold
            why = f"sequence {seq} does not read: {exc}"
    mine = [i for i, k in enumerate(keys) if k[0] == seq]
    if reader is None:
        out["ellipses_on_map_note"] = why
    elif len(mine) < 2:
        out["ellipses_on_map_note"] = f"fewer than 2 test scans on sequence {seq}"
    else:
        mine = mine[:: max(1, len(mine) // MAX_ELLIPSES)]
        test_frames = [keys[i][1] for i in mine]
        T = np.stack([reader.pose(f) for f in test_frames])
        path_xy = np.stack([reader.pose(f)[:2, 3] for f in frames])
        drawn = None if model is None else (model[0], model[1][mine])
        out["ellipses_on_map"], factor = plot_ellipses_on_map(
            T, Y_gt[mine], out_dir / "ellipses_on_map.png",
            f"sequence {seq}: predicted and Monte Carlo covariance at the test scans", drawn,
            _map_points(reader, [int(f) for f in frames]), path_xy,
        )  # fmt: skip
        out["ellipses_on_map_note"] = f"{N_SIGMA:g}-sigma x-y ellipses magnified x{factor:g}" + (
            "" if model else "; no model in the predictions table: Monte Carlo only"
        )
    return out


def _kalman_figures(out_dir, sources, t3, kf_hash, seq, seed) -> dict[str, Any]:
    out: dict[str, Any] = {}
    series = frame_series(sources.frames_root, kf_hash, seq, seed)
    if series:
        out["error_over_time"] = plot_error_over_time(
            series, out_dir / "error_over_time.png",
            f"sequence {seq} seed {seed}: position error per strategy",
        )  # fmt: skip
    else:
        out["error_over_time_note"] = (
            f"no per-frame errors of evaluation {kf_hash} for sequence {seq} seed {seed} "
            "(written by `neucov evaluate-kalman` beside its plots)"
        )
    if t3["strategies"]:
        out["ade_by_strategy"] = plot_ade_by_strategy(t3, out_dir / "ade_by_strategy.png")
    return out
