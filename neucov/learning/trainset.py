"""The training set: covariance rows from the tables (through DuckDB) joined to scans on disk.

Targets are the paper's Y (uncentred Monte Carlo covariance, [u; omega] order). Samples are drawn
with replacement with probability proportional to the largest absolute element of Y (the paper's
sampling), and augmented by a random x/y translation and yaw rotation of the scan, the covariance
moving with the adjoint: Y' = Ad_T Y Ad_T^T (the error xi = log(T_gt^-1 T_hat) is expressed in the
scan frame; moving that frame by T maps it to Ad_T xi).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from neucov.errors import DataError
from neucov.store import CovarianceRow, CovarianceStore

log = logging.getLogger(__name__)

#: A training target is a row of the covariance store (`neucov.store`).
Target = CovarianceRow


@dataclass(frozen=True)
class SkipReport:
    """Rows left out of a split, with why (counted, never silently)."""

    nonfinite_target: list[tuple[str, int]] = field(default_factory=list)
    missing_scan: list[tuple[str, int]] = field(default_factory=list)
    missing_closed_form: list[tuple[str, int]] = field(default_factory=list)
    missing_icp_result: list[tuple[str, int]] = field(default_factory=list)

    @property
    def total(self) -> int:
        return (
            len(self.nonfinite_target)
            + len(self.missing_scan)
            + len(self.missing_closed_form)
            + len(self.missing_icp_result)
        )


def load_targets(
    store: CovarianceStore,
    split: str,
    config_hash: str,
    engine: str,
    closed_form: str | None = None,
) -> tuple[list[Target], SkipReport]:
    """Rows of one split from the covariance store (at the store's table version).

    Raises DataError when the table has no split column; rows whose covariance (or, when
    ``closed_form`` names a column, whose closed form) is not finite are skipped and counted in
    the SkipReport.
    """
    skipped = SkipReport()
    targets = []
    for row in store.rows(config_hash, engine, split=split):
        if not np.all(np.isfinite(row.Y)):
            skipped.nonfinite_target.append((row.sequence, row.frame))
            log.warning(
                "%s: sequence %s frame %d: non-finite covariance, skipped",
                store.uri("covariances"),
                row.sequence,
                row.frame,
            )
            continue
        if closed_form is not None and not np.all(np.isfinite(row.closed_form(closed_form))):
            skipped.missing_closed_form.append((row.sequence, row.frame))
            log.warning(
                "%s: sequence %s frame %d: no finite cov_%s (written before the column "
                "existed?), skipped",
                store.uri("covariances"),
                row.sequence,
                row.frame,
                closed_form,
            )
            continue
        targets.append(row)
    return targets, skipped


SAMPLING_MODES = ("paper", "tempered", "uniform")


def sampling_weights(
    Y: np.ndarray, mode: str = "paper", gamma: float = 1.0, uniform_mix: float = 0.0
) -> np.ndarray:
    """(B,) sampling probabilities of the training scans.

    mode "paper": proportional to m_i = max_jk |Y_i,jk| (the paper's sampling with replacement);
    "tempered": (1 - uniform_mix) * m_i^gamma / sum m^gamma + uniform_mix / B, so gamma < 1
    flattens the paper's law (one degenerate scan metres wide otherwise outweighs thousands of
    centimetre-level streets) and the uniform part keeps every scan drawable; "uniform": 1 / B.
    """
    if mode not in SAMPLING_MODES:
        raise DataError(f"sampling mode {mode!r}: expected one of {SAMPLING_MODES}")
    m = np.abs(np.asarray(Y).reshape(len(Y), -1)).max(axis=1)
    if not np.all(np.isfinite(m)) or m.sum() <= 0:
        raise DataError("sampling weights: covariances must be finite and not all zero")
    if mode == "uniform":
        return np.full(len(m), 1.0 / len(m))
    if mode == "paper":
        return m / m.sum()
    if gamma < 0 or not 0 <= uniform_mix <= 1:
        raise DataError(
            f"tempered sampling: gamma {gamma} >= 0, uniform_mix {uniform_mix} in [0, 1]"
        )
    # m^gamma in logs: the maxima span ten decades, and m / max(m) keeps the powers in range.
    w = np.where(m > 0, np.exp(gamma * np.log(np.where(m > 0, m / m.max(), 1.0))), 0.0)
    return (1.0 - uniform_mix) * w / w.sum() + uniform_mix / len(m)


def effective_sample_size(p: np.ndarray) -> float:
    """Kish's effective sample size of sampling probabilities, 1 / sum p_i^2 (B for uniform)."""
    p = np.asarray(p, dtype=np.float64)
    return float(1.0 / np.sum((p / p.sum()) ** 2))


def random_planar_transform(
    rng: np.random.Generator, max_translation_m: float, max_yaw_rad: float
) -> np.ndarray:
    """(4, 4) T with a uniform x/y translation in [-max, max] and a uniform yaw in [-max, max]."""
    yaw = rng.uniform(-max_yaw_rad, max_yaw_rad)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = rng.uniform(-max_translation_m, max_translation_m, size=2)
    return T


def augment(
    points: np.ndarray, Y: np.ndarray, T: np.ndarray, *more: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Move a scan (N,3) by T (4,4) and its covariance with the adjoint: Y' = Ad_T Y Ad_T^T;
    every further (6, 6) covariance of the same scan (a closed form) moves alike.
    Returns (points', Y', *more')."""
    from neucov.lie import se3_adjoint

    Ad = se3_adjoint(T)
    return (points @ T[:3, :3].T + T[:3, 3], *(Ad @ C @ Ad.T for C in (Y, *more)))


class ScanStore:
    """Scans of the training set, read through the catalog's readers and kept reduced, in a
    least-recently-used cache of at most `max_bytes` (a scan evicted is read again when asked
    for), so memory stays bounded at any dataset size.

    `reader_for(sequence)` returns a SequenceReader; `reduce(points)` down-samples a scan the way
    the model expects (e.g. a voxel grid). Missing or corrupt scans are reported by `check`.
    """

    def __init__(
        self,
        reader_for: Callable[[str], object],
        reduce: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
        max_bytes: int = 2 * 2**30,
    ):
        from collections import OrderedDict

        self._reader_for = reader_for
        self._reduce = reduce
        self._readers: dict[str, object] = {}
        self._cache: OrderedDict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.max_bytes = int(max_bytes)
        self.cached_bytes = 0
        self.reads = 0

    def reader(self, sequence: str):
        if sequence not in self._readers:
            self._readers[sequence] = self._reader_for(sequence)
        return self._readers[sequence]

    def get(self, sequence: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (N,3) float32 in the LiDAR frame, reflectance (N,) float32)."""
        key = (sequence, frame)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        scan = self.reader(sequence).scan(frame)
        self.reads += 1
        pts, refl = self._reduce(scan.points_velo, scan.reflectance)
        value = (pts.astype(np.float32), refl.astype(np.float32))
        self._cache[key] = value
        self.cached_bytes += value[0].nbytes + value[1].nbytes
        while self.cached_bytes > self.max_bytes and len(self._cache) > 1:
            _, (p, r) = self._cache.popitem(last=False)
            self.cached_bytes -= p.nbytes + r.nbytes
        return value

    def check(self, targets: Sequence[Target], skipped: SkipReport) -> list[Target]:
        """Keep the targets whose scan can be read; the others are counted as missing."""
        kept = []
        for t in targets:
            try:
                self.get(t.sequence, t.frame)
            except DataError as exc:
                log.warning("training set: %s (skipped)", exc)
                skipped.missing_scan.append((t.sequence, t.frame))
                continue
            kept.append(t)
        return kept


def icp_result_poses(
    store: CovarianceStore, config_hash: str, engine: str
) -> dict[tuple[str, int], np.ndarray]:
    """(sequence, frame) -> (4, 4) T_map_scan the first trial's ICP returned, in the local map's
    frame (where the ground truth is the identity): the pose generation computed the closed
    forms at the ICP result from (`neucov.generation.icp_result_pose`), rebuilt from the
    trials table's xi_err of trial 0 of ``config_hash`` and ``engine``."""
    from neucov.generation import icp_result_pose
    from neucov.sql import connect, connection_errors

    con = connect({"trials": store.uri("trials")})
    try:
        if "trials" in connection_errors(con):
            raise DataError(
                f"the trials table cannot be read: {connection_errors(con)['trials']}",
                path=store.uri("trials"),
            )
        rows = con.execute(
            "SELECT sequence, frame, xi_err FROM trials WHERE trial = 0 AND config_hash = $h "
            "AND engine = $e",
            {"h": config_hash, "e": engine},
        ).fetchall()
    finally:
        con.close()
    out = {}
    for seq, frame, xi in rows:
        xi = np.asarray(xi, dtype=np.float64)
        if xi.shape == (6,) and np.all(np.isfinite(xi)):
            out[(str(seq), int(frame))] = icp_result_pose(xi)
    return out


class MapFeatureStore:
    """Each training scan's features against its prior map at its ICP result
    (`neucov.learning.map_features`), as a deployed filter has them: the map is draw 0 (the
    filter's), rebuilt with generation's `ProblemBuilder` (same settings and seed, so the same
    map), and the pose is the first trial's ICP result. Features are computed once per scan and
    kept (6 doubles per reduced point).

    Parameters
    ----------
    reader_for : sequence -> SequenceReader; settings : the local-map section of generation;
    seed : generation's seed (the mapping-pose noise); max_correspondence_m : the inlier radius
    (cfg.icp's); T_icp : (sequence, frame) -> (4, 4) ICP result (`icp_result_poses`).
    """

    def __init__(
        self,
        reader_for: Callable[[str], object],
        settings,
        seed: int,
        max_correspondence_m: float,
        T_icp: dict[tuple[str, int], np.ndarray],
    ):
        self._reader_for = reader_for
        self.settings, self.seed = settings, seed
        self.max_correspondence_m = float(max_correspondence_m)
        self.T_icp = dict(T_icp)
        self._builders: dict[str, object] = {}
        self._cache: dict[tuple[str, int], np.ndarray] = {}

    def has(self, sequence: str, frame: int) -> bool:
        return (sequence, int(frame)) in self.T_icp

    def prior(self, sequence: str, frame: int):
        """The prior map (draw 0) of a frame, in its local map frame."""
        from neucov.generation import ProblemBuilder
        from neucov.learning.map_features import PriorMap

        if sequence not in self._builders:
            reader = self._reader_for(sequence)
            self._builders[sequence] = ProblemBuilder(reader, self.settings, self.seed)
        lmap = self._builders[sequence].build(int(frame), 0).local_map
        return PriorMap(lmap.points, lmap.normals)

    def features(self, sequence: str, frame: int, points_scan: np.ndarray) -> np.ndarray:
        """(N, 6) map features of the reduced scan ``points_scan`` (N, 3), scan frame."""
        from neucov.learning.map_features import map_features

        key = (sequence, int(frame))
        if key not in self._cache:
            if key not in self.T_icp:
                raise DataError("no ICP result (trial 0) for the map features", frame=frame)
            self._cache[key] = map_features(
                points_scan, self.prior(*key), self.T_icp[key], self.max_correspondence_m
            )
        return self._cache[key]
