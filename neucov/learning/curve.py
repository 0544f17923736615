"""The learning curve: test KL against the number of training scans.

For every size n and seed, a seeded subset of n training scans (nested: the subset of a smaller
n is inside that of a larger one, for the same seed) trains the configured model from scratch
with the run's own settings, validation split and early stopping; the test split's per-scan KL
(floored and bare, neucov.learning.table2.kl_per_scan) gives each point. The study's data budget
(scans, trials, epochs) is read off this curve: where more scans stop lowering the test KL.
Nothing here tunes on the test split: the sizes are fixed before the run, and early stopping
uses the validation split alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from neucov.config import NeucovConfig
from neucov.errors import NeucovError
from neucov.figures import save_figure
from neucov.learning.data import TrainingData
from neucov.learning.fit import train_model
from neucov.learning.table2 import kl_per_scan


@dataclass(frozen=True)
class CurvePoint:
    """One training run of the curve.

    n_train : training scans used; seed : the subset's and the training's seed.
    test_kl_median, test_kl_mean : floored KL over the test scans, in the run's
        ``train.kl_direction``; test_kl_bare_median : bare.
    best_val_kl : the run's mean validation KL at its best epoch; best_epoch : that epoch.
    seconds : the run's wall-clock time.
    """

    n_train: int
    seed: int
    test_kl_median: float
    test_kl_mean: float
    test_kl_bare_median: float
    best_val_kl: float
    best_epoch: int
    seconds: float


def nested_subset(n_items: int, n: int, seed: int) -> np.ndarray:
    """The first n of a seeded permutation of range(n_items), sorted: nested in n."""
    if not 0 < n <= n_items:
        raise NeucovError(f"learning curve: a subset of {n} from {n_items} training scans")
    order = np.random.default_rng(seed).permutation(n_items)
    return np.sort(order[:n])


def learning_curve(
    data: TrainingData,
    cfg: NeucovConfig,
    sizes: Sequence[int],
    checkpoint_root: Path,
    seeds: Sequence[int] = (0,),
    on_point: Callable[[CurvePoint], None] | None = None,
) -> list[CurvePoint]:
    """Train on nested subsets of the training split and score each on the whole test split.

    Parameters
    ----------
    data : the splits (neucov.learning.fit.load_data); validation and test are used whole.
    cfg : the run's settings (model, train); ``train.seed`` is replaced by each seed.
    sizes : training-set sizes, each at most the training split's size.
    checkpoint_root : each run checkpoints under ``n<size>-seed<seed>`` (never resumed).
    seeds : one run per size and seed.
    on_point : called with every finished point (the edge logs it).

    Raises
    ------
    NeucovError : a size out of range, or an empty test split.
    """
    train, test = data["train"], data["test"]
    if len(test) == 0:
        raise NeucovError("learning curve: the test split is empty")
    points, direction = [], cfg.train.kl_direction
    for seed in seeds:
        run_cfg = cfg.model_copy(update={"train": cfg.train.model_copy(update={"seed": int(seed)})})
        for n in sorted(int(s) for s in sizes):
            index = nested_subset(len(train), n, int(seed))
            subset = train.subset(index)
            t0 = time.perf_counter()
            trained = train_model(
                replace(data, splits={**data.splits, "train": subset}),
                run_cfg,
                Path(checkpoint_root) / f"n{n}-seed{seed}",
                resume=False,
            )
            kl = kl_per_scan(trained.Y_test, test.Y, direction=direction)
            bare = kl_per_scan(trained.Y_test, test.Y, floored=False, direction=direction)
            point = CurvePoint(
                n_train=n,
                seed=int(seed),
                test_kl_median=float(np.nanmedian(kl)),
                test_kl_mean=float(np.nanmean(kl)),
                test_kl_bare_median=float(np.nanmedian(bare)),
                best_val_kl=trained.best_val_kl,
                best_epoch=trained.best_epoch,
                seconds=time.perf_counter() - t0,
            )
            points.append(point)
            if on_point is not None:
                on_point(point)
    return points


def curve_markdown(points: Sequence[CurvePoint]) -> str:
    """The curve as a table: per size, the median test KL's mean over seeds and its range."""
    lines = [
        "| training scans | runs | test KL median (mean over runs) | range | test KL mean | "
        "best val KL |",
        "|---|---|---|---|---|---|",
    ]
    for n in sorted({p.n_train for p in points}):
        runs = [p for p in points if p.n_train == n]
        med = np.array([p.test_kl_median for p in runs])
        lines.append(
            f"| {n} | {len(runs)} | {med.mean():.4g} | [{med.min():.4g}, {med.max():.4g}] | "
            f"{np.mean([p.test_kl_mean for p in runs]):.4g} | "
            f"{np.mean([p.best_val_kl for p in runs]):.4g} |"
        )
    return "\n".join(lines)


def plot_curve(points: Sequence[CurvePoint], path: str | Path, title: str = "") -> Path:
    """Test median KL (floored) against training scans, every run a dot, the mean a line; PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({p.n_train for p in points})
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.scatter([p.n_train for p in points], [p.test_kl_median for p in points], s=14, alpha=0.6)
    means = [np.mean([p.test_kl_median for p in points if p.n_train == n]) for n in sizes]
    ax.plot(sizes, means, "k-", label="mean over seeds")
    ax.set_xscale("log")
    ax.set_xlabel("training scans")
    ax.set_ylabel("test KL, median (floored)")
    ax.set_title(title or "learning curve")
    ax.legend()
    fig.tight_layout()
    saved = save_figure(fig, path)
    plt.close(fig)
    return saved
