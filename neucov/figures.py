"""Writing a figure: one place for what every plot of the stages does when it saves.

The folder is created, the PNG is written beside its final name and moved there, so a reader
(the MLflow artifact logger, a browser refreshing the reports folder) never sees half a file.
"""

from __future__ import annotations

from pathlib import Path


def save_figure(fig, path: str | Path, dpi: int = 90) -> Path:
    """Save a matplotlib figure as ``path`` (PNG) atomically; returns the path. The caller
    closes a pyplot figure (a plain ``matplotlib.figure.Figure`` needs no closing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=dpi)
    tmp.replace(path)
    return path
