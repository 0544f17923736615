"""Training data: targets per split from the covariances table, scans reduced as the model
expects, the paper's weighted sampling with replacement, and the planar augmentation.

Everything random in an epoch is drawn from a generator seeded by (train seed, epoch), so an
epoch's batches do not depend on what ran before it: a resumed run sees the same batches as an
uninterrupted one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from neucov.errors import DataError
from neucov.learning.trainset import (
    MapFeatureStore,
    ScanStore,
    SkipReport,
    Target,
    augment,
    load_targets,
    random_planar_transform,
    sampling_weights,
)
from neucov.store import SPLITS, CovarianceStore


def voxel_indices(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(M,) ascending indices of the first point of every occupied voxel (edge ``voxel_m``)."""
    if voxel_m <= 0 or len(points) == 0:
        return np.arange(len(points))
    cells = np.floor(np.asarray(points, dtype=np.float64) / voxel_m).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return np.sort(first)


def voxel_reduce(
    points: np.ndarray, reflectance: np.ndarray, voxel_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Keep the first point of every occupied voxel; ``voxel_m`` 0 keeps every point.

    points (N, 3) [m], reflectance (N,) -> (M, 3) float64, (M,) in the input's order.
    """
    points = np.asarray(points, dtype=np.float64)
    reflectance = np.asarray(reflectance, dtype=np.float64).reshape(-1)
    idx = voxel_indices(points, voxel_m)
    return points[idx], reflectance[idx]


def fixed_size(
    points: np.ndarray, reflectance: np.ndarray, n_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample (without replacement) or pad (repeating random points) a scan to n_points."""
    n = len(points)
    if n == 0:
        raise DataError("cannot resample an empty scan to a fixed size")
    if n >= n_points:
        idx = np.sort(rng.choice(n, size=n_points, replace=False))
    else:
        idx = np.concatenate([np.arange(n), rng.choice(n, size=n_points - n, replace=True)])
    return points[idx], reflectance[idx]


@dataclass(frozen=True)
class SamplingSpec:
    """The training sampling law (neucov.learning.trainset.sampling_weights): mode, gamma,
    uniform mix."""

    mode: str = "paper"
    gamma: float = 1.0
    uniform_mix: float = 0.0

    def weights(self, Y: np.ndarray) -> np.ndarray:
        return sampling_weights(Y, self.mode, self.gamma, self.uniform_mix)


def epoch_indices(
    rng: np.random.Generator, Y: np.ndarray, n_samples: int, sampling: SamplingSpec | None = None
) -> np.ndarray:
    """(n_samples,) indices drawn with replacement; by default P(i) proportional to
    max_jk |Y_i,jk| (the paper's sampling; the same law as torch's WeightedRandomSampler)."""
    p = (sampling or SamplingSpec()).weights(Y)
    return rng.choice(len(Y), size=n_samples, replace=True, p=p)


@dataclass(frozen=True)
class ScanPreparer:
    """How a raw scan becomes a network input: voxel reduction, then (PointNet++) a fixed size.

    Used alike by training, evaluation and the logged MLflow model, so all three see the same
    inputs. At inference the fixed-size draw is seeded by 0 per scan.
    """

    scan_voxel_m: float
    n_points: int | None = None

    def reduce(self, points: np.ndarray, reflectance: np.ndarray):
        return voxel_reduce(points, reflectance, self.scan_voxel_m)

    def finish(
        self, points: np.ndarray, reflectance: np.ndarray, rng: np.random.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """Reduced points (N, 3) -> float32 tensors, resampled to n_points when set."""
        if self.n_points:
            points, reflectance = fixed_size(
                points, reflectance, self.n_points, rng or np.random.default_rng(0)
            )
        return (
            torch.as_tensor(np.asarray(points, dtype=np.float32)),
            torch.as_tensor(np.asarray(reflectance, dtype=np.float32)),
        )

    def __call__(self, points: np.ndarray, reflectance: np.ndarray) -> tuple[Tensor, Tensor]:
        """A raw scan (N, 3), (N,) -> network input tensors (inference path)."""
        return self.finish(*self.reduce(points, reflectance))

    def with_map(
        self,
        points: np.ndarray,
        reflectance: np.ndarray,
        prior,
        T_map_scan: np.ndarray,
        max_correspondence_m: float,
    ) -> tuple[Tensor, Tensor]:
        """A map-aware network's input (inference path): the reduced scan, each point's
        reflectance followed by its map features against ``prior`` (a
        `neucov.learning.map_features.PriorMap`) at the ICP result ``T_map_scan`` (4, 4)."""
        from neucov.learning.map_features import map_features

        pts, refl = self.reduce(points, reflectance)
        F = map_features(pts, prior, T_map_scan, max_correspondence_m)
        return self.finish(pts, np.column_stack((refl, F)))


@dataclass(frozen=True)
class Batch:
    """Network inputs and targets: scans [(points, reflectance)], Y (B, 6, 6) float64, and the
    hybrid network's closed forms at the ICP result (B, 6, 6) float64 (None for a split loaded
    without them), moved with the scans by the augmentation."""

    scans: list[tuple[Tensor, Tensor]]
    Y: Tensor
    keys: list[tuple[str, int]]
    closed_form: Tensor | None = None

    def to(self, device: torch.device) -> Batch:
        scans = [(p.to(device), r.to(device)) for p, r in self.scans]
        C = None if self.closed_form is None else self.closed_form.to(device)
        return Batch(scans, self.Y.to(device), self.keys, C)


@dataclass(frozen=True)
class AugmentSpec:
    """Random x/y translation in [-max, max] m and yaw in [-max, max] deg (train split only)."""

    max_translation_m: float
    max_yaw_deg: float


class SplitData:
    """Targets of one split with their reduced scans (read through a ScanStore).

    ``closed_form`` names the covariance-row column the hybrid network takes beside each scan
    (`neucov.store.CLOSED_FORMS`, "hessian_icp": at the ICP result); its matrices are ``C``.
    ``map_store`` (a map-aware network): each scan's reflectance column is followed by its map
    features at the ICP result (`MapFeatureStore`), turned with the scan by the augmentation.
    """

    def __init__(
        self,
        split: str,
        targets: Sequence[Target],
        store: ScanStore,
        closed_form: str | None = None,
        map_store: MapFeatureStore | None = None,
    ):
        self.split = split
        self.map_store = map_store
        self.targets = list(targets)
        self.store = store
        self.closed_form = closed_form
        self.Y = np.stack([t.Y for t in self.targets]) if self.targets else np.zeros((0, 6, 6))
        self.C = None
        if closed_form is not None:
            forms = [t.closed_form(closed_form) for t in self.targets]
            self.C = np.stack(forms) if forms else np.zeros((0, 6, 6))

    def subset(self, indices: Sequence[int]) -> SplitData:
        """The targets at ``indices`` (a nested training subset), same store and closed form."""
        return SplitData(
            self.split,
            [self.targets[i] for i in indices],
            self.store,
            self.closed_form,
            self.map_store,
        )

    def __len__(self) -> int:
        return len(self.targets)

    def scan(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Reduced points (N, 3) and reflectance (N,), or (N, 7) with the map features."""
        t = self.targets[i]
        points, refl = self.store.get(t.sequence, t.frame)
        if self.map_store is not None:
            F = self.map_store.features(t.sequence, t.frame, points)
            refl = np.column_stack((refl, F))
        return points, refl

    def batch(
        self,
        indices: Sequence[int],
        preparer: ScanPreparer,
        rng: np.random.Generator | None = None,
        aug: AugmentSpec | None = None,
    ) -> Batch:
        """The samples at ``indices``; with ``aug`` each is moved by its own random T."""
        scans, Ys, Cs = [], [], []
        for i in indices:
            points, refl = self.scan(i)
            Y = self.Y[i]
            C = None if self.C is None else self.C[i]
            if aug is not None and rng is not None:
                T = random_planar_transform(
                    rng, aug.max_translation_m, math.radians(aug.max_yaw_deg)
                )
                extra = [] if C is None else [C]
                points, Y, *moved = augment(points.astype(np.float64), Y, T, *extra)
                C = moved[0] if moved else None
                if refl.ndim == 2:
                    from neucov.learning.map_features import rotate_map_features

                    refl = np.column_stack(
                        (refl[:, 0], rotate_map_features(refl[:, 1:], T[:3, :3]))
                    )
            scans.append(preparer.finish(points, refl, rng))
            Ys.append(Y)
            Cs.append(C)
        keys = [(self.targets[i].sequence, self.targets[i].frame) for i in indices]
        C_batch = None if self.C is None else torch.as_tensor(np.stack(Cs), dtype=torch.float64)
        return Batch(scans, torch.as_tensor(np.stack(Ys), dtype=torch.float64), keys, C_batch)

    def ordered_batches(self, batch_size: int, preparer: ScanPreparer) -> Iterator[Batch]:
        """Every sample once, in table order, unaugmented (validation, test)."""
        for start in range(0, len(self), batch_size):
            yield self.batch(range(start, min(start + batch_size, len(self))), preparer)

    def epoch_batches(
        self,
        epoch: int,
        seed: int,
        batch_size: int,
        n_samples: int,
        preparer: ScanPreparer,
        aug: AugmentSpec | None,
        sampling: SamplingSpec | None = None,
    ) -> Iterator[Batch]:
        """One epoch: n_samples drawn with replacement under `sampling` (default the paper's,
        probability proportional to max |Y_ij|), from a generator seeded by (seed, epoch)."""
        rng = np.random.default_rng([seed, epoch])
        indices = epoch_indices(rng, self.Y, n_samples, sampling)
        for start in range(0, n_samples, batch_size):
            yield self.batch(indices[start : start + batch_size].tolist(), preparer, rng, aug)


@dataclass(frozen=True)
class TrainingData:
    """The three splits and what was left out of them. ``val_icp_errors``: per validation scan
    (in the split's order) ICP's errors on the filter's own map, (n_k, 6) [u; omega], for the
    calibration (neucov.learning.calibration); None when not read."""

    splits: dict[str, SplitData]
    skipped: dict[str, SkipReport]
    config_hash: str | None
    table_version: int | None = None
    val_icp_errors: tuple[np.ndarray, ...] | None = None

    def __getitem__(self, split: str) -> SplitData:
        return self.splits[split]


def load_training_data(
    store: CovarianceStore,
    reader_for: Callable[[str], object],
    preparer: ScanPreparer,
    config_hash: str,
    engine: str,
    splits: Sequence[str] = SPLITS,
    closed_form: str | None = None,
    map_store: MapFeatureStore | None = None,
) -> TrainingData:
    """Targets of the splits from the covariance store and their scans through the readers.

    ``closed_form`` (a hybrid network's input column, "hessian_icp"): rows without a finite one
    (written before the column existed) are skipped and counted like the others.
    ``map_store`` (a map-aware network's map features): rows without an ICP result in the
    trials table are skipped and counted (``missing_icp_result``).

    Every split is read from one version of the table: the store's version, else the newest
    when the call starts (recorded in the result), so rows committed meanwhile never mix in.
    Rows with a non-finite covariance or a scan that cannot be read are counted in ``skipped``
    (never silently). Raises DataError when the training split ends up empty.
    """
    from neucov import tables

    root = store.uri("covariances")
    if store.version is None:
        store = store.at_version(tables.version(root))
    scans = ScanStore(reader_for, preparer.reduce)
    out, skipped = {}, {}
    for split in splits:
        targets, report = load_targets(store, split, config_hash, engine, closed_form)
        if map_store is not None:
            report.missing_icp_result.extend(
                (t.sequence, t.frame) for t in targets if not map_store.has(t.sequence, t.frame)
            )
            targets = [t for t in targets if map_store.has(t.sequence, t.frame)]
        kept = scans.check(targets, report)
        out[split] = SplitData(split, kept, scans, closed_form, map_store)
        skipped[split] = report
    if "train" in out and len(out["train"]) == 0:
        raise DataError(
            f"no usable training rows (config hash {config_hash}, engine {engine}; skipped "
            f"{skipped['train'].total})",
            path=root,
        )
    return TrainingData(out, skipped, config_hash, store.version)
