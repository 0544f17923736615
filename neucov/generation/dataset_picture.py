"""A picture of the covariance dataset: per sequence, each axis's standard deviation along the
drive and the wrong-minimum fraction (`frac_off`: the share of a frame's trials that ended more
than the config's off threshold from the truth).

`dataset_picture(covariances_root, out_dir)` writes `dataset.md` (one row per sequence) and one
PNG per sequence, and returns what it wrote with the per-sequence numbers (for MLflow metrics).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neucov.figures import legend_outside, new_figure, plain_log_ticks, save_figure
from neucov.sql import AXES, connect

UNITS = ("cm", "cm", "cm", "deg", "deg", "deg")
_AXIS_COLOURS = ("tab:blue", "tab:orange", "tab:green")  # x / roll, y / pitch, z / yaw
_SCALE = np.array([100.0, 100.0, 100.0, *(3 * [180.0 / np.pi])])  # m -> cm, rad -> deg


@dataclass(frozen=True)
class SequencePicture:
    sequence: str
    frames: np.ndarray  # (F,) frame numbers along the drive
    sigma: np.ndarray  # (F, 6) standard deviations, cm for x, y, z and deg for the rotations
    frac_off: np.ndarray  # (F,) wrong-minimum fraction per frame

    def metrics(self) -> dict[str, float]:
        out = {f"dataset_{self.sequence}_frac_off": float(self.frac_off.mean())}
        for i, axis in enumerate(AXES):
            out[f"dataset_{self.sequence}_median_sigma_{axis}"] = float(np.median(self.sigma[:, i]))
        return out


@dataclass(frozen=True)
class DatasetPicture:
    markdown: str
    files: list[Path] = field(default_factory=list)
    sequences: list[SequencePicture] = field(default_factory=list)

    def metrics(self) -> dict[str, float]:
        return {k: v for s in self.sequences for k, v in s.metrics().items()}


def read_sequences(covariances_root: Path, config_hash: str | None = None) -> list[SequencePicture]:
    con = connect({"covariances": covariances_root})
    where, params = ("WHERE config_hash = ?", [config_hash]) if config_hash else ("", [])
    rows = con.execute(
        "SELECT sequence, frame, cov_std_axes(cov) AS sd, frac_off FROM covariances "
        f"{where} ORDER BY sequence, frame",
        params,
    ).fetchall()
    out = []
    for seq in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == seq]
        out.append(
            SequencePicture(
                seq,
                np.array([r[1] for r in mine]),
                np.array([r[2] for r in mine], dtype=np.float64) * _SCALE,
                np.array([r[3] for r in mine], dtype=np.float64),
            )
        )
    return out


def _plot(p: SequencePicture, path: Path) -> Path:
    fig = new_figure(10.0, 6.5)
    ax_t, ax_r, ax_f = fig.subplots(3, 1, sharex=True)
    for i, colour in enumerate(_AXIS_COLOURS):
        ax_t.semilogy(p.frames, p.sigma[:, i], color=colour, label=AXES[i])
        ax_r.semilogy(p.frames, p.sigma[:, 3 + i], color=colour, label=AXES[3 + i])
    ax_t.set_ylabel("sigma [cm]")
    ax_r.set_ylabel("sigma [deg]")
    ax_f.plot(p.frames, p.frac_off, color="tab:red", label="wrong minimum")
    ax_f.set_ylabel("wrong-minimum\nfraction")
    ax_f.set_ylim(0.0, max(0.05, 1.1 * float(np.nanmax(p.frac_off, initial=0.0))))
    ax_f.set_xlabel("frame")
    plain_log_ticks(ax_t.yaxis)
    plain_log_ticks(ax_r.yaxis)
    for ax in (ax_t, ax_r, ax_f):
        ax.grid(True, which="major", alpha=0.3)
        legend_outside(ax)
    ax_t.set_title(f"sequence {p.sequence}: ICP error standard deviation along the drive")
    return save_figure(fig, path, dpi=110)


def markdown(sequences: list[SequencePicture]) -> str:
    head = " | ".join(f"median sigma {a} [{u}]" for a, u in zip(AXES, UNITS, strict=True))
    lines = [
        "# The covariance dataset",
        "",
        f"| sequence | frames | {head} | wrong-minimum fraction (mean) | frames with any |",
        "|---" * (9 + 1) + "|",
    ]
    for p in sequences:
        med = " | ".join(f"{v:.3g}" for v in np.median(p.sigma, axis=0))
        lines.append(
            f"| {p.sequence} | {len(p.frames)} | {med} | {p.frac_off.mean():.3f} | "
            f"{int((p.frac_off > 0).sum())} |"
        )
    return "\n".join(lines) + "\n"


def dataset_picture(
    covariances_root: Path, out_dir: Path, config_hash: str | None = None
) -> DatasetPicture:
    """Write dataset.md and sequence_<seq>.png under `out_dir` (rows of `config_hash` only when
    given); an empty table gives a markdown that says so and no plot."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sequences = read_sequences(covariances_root, config_hash)
    text = markdown(sequences) if sequences else "# The covariance dataset\n\nno rows yet\n"
    files = [out_dir / "dataset.md"]
    files[0].write_text(text)
    files += [_plot(p, out_dir / f"sequence_{p.sequence}.png") for p in sequences]
    return DatasetPicture(text, files, sequences)
