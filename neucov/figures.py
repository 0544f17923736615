"""What every plot of the stages shares: how a figure is made and saved, and how a strategy looks.

A figure is a matplotlib.figure.Figure on the Agg canvas (no global backend, no window). It is
written beside its final name and moved there, so a reader (the MLflow artifact logger, a browser
refreshing the reports folder) never sees half a file.

:data:`STRATEGY_STYLES` gives each Kalman covariance strategy one (colour, line style) that every
plot uses, so a strategy looks the same in every figure of a report: a family shares a colour
(fixed-covariance variants orange, learned blue, oracles green, closed forms purple and brown)
and its members differ by line style. :func:`strategy_styles` extends it to names it does not
know (the floor-sensitivity rows ``oracle_floor_x<f>``, new strategies) without a repeat.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

#: (colour, line style) of each strategy; no two the same.
STRATEGY_STYLES: dict[str, tuple[str, str]] = {
    "icp_only": ("tab:red", "-"),
    "fixed": ("tab:orange", "-"),
    "fixed_test_mean": ("tab:orange", ":"),
    "fixed_predicted": ("tab:orange", "--"),
    "untrained": ("tab:gray", "-."),
    "predicted": ("tab:blue", "-"),
    "predicted_uncalibrated": ("tab:blue", "--"),
    "oracle_own_map": ("tab:green", ":"),
    "oracle_other_draws": ("tab:green", "-"),
    "hessian": ("tab:purple", ":"),
    "censi": ("tab:brown", ":"),
    "hessian_icp": ("tab:purple", "-"),
    "censi_icp": ("tab:brown", "-"),
    "regrid_icp": ("tab:cyan", "-"),
}
#: The Monte Carlo covariance (the dataset's ground truth) and the ground-truth path.
REFERENCE_STYLE = ("black", "-")
_EXTRA_COLOURS = ("tab:olive", "tab:pink", "black", "tab:gray")
_LINE_STYLES = ("-", "--", ":", "-.")


def strategy_styles(strategies: Iterable[str]) -> dict[str, tuple[str, str]]:
    """(colour, line style) for each name: its entry in :data:`STRATEGY_STYLES` (through
    neucov.evaluation.strategies.canonical), else the next combination no known strategy uses,
    in sorted order of the unknown names, so the styles of one call are all different."""
    from neucov.evaluation.strategies import canonical

    names = list(dict.fromkeys(strategies))
    out = {s: STRATEGY_STYLES[canonical(s)] for s in names if canonical(s) in STRATEGY_STYLES}
    used = set(STRATEGY_STYLES.values())
    free = ((c, ls) for c in _EXTRA_COLOURS for ls in _LINE_STYLES if (c, ls) not in used)
    for s in sorted(s for s in names if s not in out):
        out[s] = next(free, ("black", (0, (1, 4))))
    return {s: out[s] for s in names}


def strategy_style(strategy: str) -> tuple[str, str]:
    """(colour, line style) of one strategy (an unknown one gets the first free combination;
    use :func:`strategy_styles` to style several unknown names at once)."""
    return strategy_styles([strategy])[strategy]


def nice_factor(x: float) -> float:
    """The largest of 1, 2, 5 x 10^k not above x: a magnification a reader can quote."""
    import math

    if not math.isfinite(x) or x <= 0:
        return 1.0
    k = math.floor(math.log10(x))
    return max(m * 10.0**k for m in (1, 2, 5) if m * 10.0**k <= x)


def new_figure(width_in: float = 8.0, height_in: float = 6.0):
    """A Figure with constrained layout on the Agg canvas (nothing global, nothing to close)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plain_log_ticks(axis, minor: bool = True) -> None:
    """Label a log axis (ax.yaxis, ax.xaxis) with plain numbers (0.3, 1, 20) instead of powers
    like 3 x 10^-1; the minor ticks too, small, unless ``minor`` is False (an axis over many
    decades, whose minor labels would run into each other)."""
    from matplotlib.ticker import FormatStrFormatter, NullFormatter

    axis.set_major_formatter(FormatStrFormatter("%g"))
    axis.set_minor_formatter(FormatStrFormatter("%g") if minor else NullFormatter())
    axis.set_tick_params(which="minor", labelsize="x-small")


def legend_outside(ax, where: str = "right", **kwargs) -> None:
    """The axes' legend outside the data area, so no line hides under it: to the ``right``, or
    ``below`` the axes in two columns (long labels, wide plots)."""
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return
    if where == "below":
        place = {"loc": "upper center", "bbox_to_anchor": (0.5, -0.14), "ncols": 2}
    else:
        place = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0)}
    ax.legend(handles, labels, borderaxespad=0.0, fontsize="small", **place, **kwargs)


def save_figure(fig, path: str | Path, dpi: int = 90) -> Path:
    """Save a matplotlib figure as ``path`` (PNG) atomically; returns the path. The caller
    closes a pyplot figure (a plain ``matplotlib.figure.Figure`` needs no closing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=dpi)
    tmp.replace(path)
    return path
