"""Covariance dataset generation, the library side of the `generate_covariances` flow.

The flow's steps, as the paper states them, per reference scan k:
load scans -> local map in scan k's frame -> n perturbed ICP trials -> covariance -> write rows.

`plan_generation` picks the reference frames (the train/val/test selection) and cuts them into
shards of contiguous frames; `process_shard` runs one shard: it loads each scan it needs once and
reuses it for all the neighbouring local maps, writes one file per table, and turns a failing scan
into a failures row while the others go on. A re-run with the same config hash skips the frames
already written.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neucov import tables
from neucov.config import NeucovConfig
from neucov.datasets.reader import SequenceReader
from neucov.errors import ConfigError, DataError, NeucovError
from neucov.generation.deadline import run_frame
from neucov.generation.localmap import ProblemBuilder
from neucov.generation.splits import decode_candidates
from neucov.icp.engine import IcpEngine
from neucov.icp.factory import engine_name, make_engine

log = logging.getLogger(__name__)

TABLES = ("covariances", "trials", "failures", "configs")

#: The split of a frame that a run asked for explicitly but the split plan does not select.
UNASSIGNED = "unassigned"


class IncompleteGenerationError(NeucovError):
    """A run that ended with frames (or shards) it could not process. ``summary`` is the run's
    summary (the generate flow's dict, its markdown naming each frame and its cause)."""

    def __init__(self, message: str, summary: Mapping | None = None):
        super().__init__(message)
        self.summary = dict(summary or {})


@dataclass(frozen=True)
class Shard:
    """Contiguous reference frames of one sequence, processed by one task."""

    sequence: str
    frames: tuple[int, ...]
    splits: tuple[str, ...]

    @property
    def shard_id(self) -> str:
        return f"{self.frames[0]:06d}-{self.frames[-1]:06d}"


@dataclass(frozen=True)
class ShardReport:
    sequence: str
    shard_id: str
    done: int
    failed: int
    skipped: int
    trials: int
    seconds: float
    #: "frame (stage): error: message" of each frame that failed in this run.
    failures: tuple[str, ...] = field(default_factory=tuple)
    #: Frames whose rows were built from inputs that changed since, built again.
    rebuilt: int = 0
    #: "frame (stage): error: message" of frames skipped because they failed before from the
    #: same inputs (unresolved failures; `retry_failed` retries them).
    known_failures: tuple[str, ...] = field(default_factory=tuple)


def candidate_frames(
    reader: SequenceReader,
    frame_range: tuple[int, int] | None,
    n_prev: int,
    n_next: int,
    edge_policy: str,
) -> list[int]:
    """Frames with a scan, inside the optional inclusive range, that the edge policy keeps."""
    from neucov.generation.localmap import local_map_frames

    available = [f for f in reader.frames if reader.has_scan(f)]
    if not available:  # a sequence without scans offers no reference frame
        return []
    lo, hi = frame_range if frame_range else (min(available), max(available))
    return [
        f
        for f in available
        if lo <= f <= hi and local_map_frames(f, available, n_prev, n_next, edge_policy) is not None
    ]


def dataset_candidates(
    readers: Mapping[str, SequenceReader], cfg: NeucovConfig
) -> dict[str, list[int]]:
    """Every candidate reference frame of every sequence of the dataset: what a split plan is
    drawn over."""
    lm = cfg.local_map
    return {
        seq: candidate_frames(r, None, lm.n_prev, lm.n_next, lm.edge_policy)
        for seq, r in readers.items()
    }


def plan(
    readers: Mapping[str, SequenceReader],
    cfg: NeucovConfig,
    sequences: Sequence[str] | None = None,
    frame_ranges: Mapping[str, tuple[int, int]] | None = None,
    table_roots: Mapping[str, str | Path] | None = None,
) -> tuple[list[Shard], dict[str, int]]:
    """The shards of a run over `readers`, every sequence of the dataset (the split plan is
    drawn over all of them), for the selected `sequences` (default all) and inclusive frame
    ranges. Raises ConfigError for a range that selects no frame or a sequence not in the
    dataset.

    With `table_roots`, the plan is the one stored with the config's rows there (drawn over
    the dataset as it was then; :func:`neucov.generation.splits.stored_plan` says how frames
    that joined since are placed) and the run is checked against the rows already there: its
    test drives must be those the profile's rows were made with, and its splits those of the
    rows (:class:`~neucov.generation.splits.SplitPlanError` otherwise). Reads only."""
    lm = cfg.local_map
    every = dataset_candidates(readers, cfg)
    if table_roots is not None:
        check_test_drives(table_roots, cfg)
    chosen = list(sequences or readers)
    unknown = [s for s in chosen if s not in readers]
    if unknown:
        raise ConfigError(f"sequence(s) {unknown} not in the dataset; it has {sorted(readers)}")
    requested = {}
    for seq in chosen:
        rng = (frame_ranges or {}).get(seq)
        if rng is not None:
            lo, hi = rng
            if lo > hi:
                raise ConfigError(
                    f"frame range {lo}:{hi} of sequence {seq} is empty (FIRST > LAST)"
                )
            scans = [f for f in readers[seq].frames if readers[seq].has_scan(f)]
            if not scans:
                raise ConfigError(f"sequence {seq}: no scans at all")
            if hi < scans[0] or lo > scans[-1]:
                raise ConfigError(
                    f"frame range {lo}:{hi}: sequence {seq} has scans of frames "
                    f"{scans[0]}..{scans[-1]} only"
                )
            requested[seq] = [f for f in every[seq] if lo <= f <= hi]
            if not requested[seq]:
                raise ConfigError(
                    f"frame range {lo}:{hi} of sequence {seq} holds no usable reference frame "
                    f"(usable: {_span(every[seq])})"
                )
        else:
            requested[seq] = None  # the plan's frames
    stored, taken = None, frozenset()
    if table_roots is not None:
        configs = _configs(table_roots)
        taken = frozenset(r["config_hash"] for r in configs)
        stored = next(
            (
                decode_candidates(r["split_plan"])
                for r in configs
                if r["config_hash"] == cfg.result_hash() and r.get("split_plan")
            ),
            None,
        )
    shards, counts = plan_generation(every, cfg, requested, stored, taken)
    if table_roots is not None:
        check_rows_agree(table_roots, cfg, shards)
    if not any(s.frames for s in shards):
        raise ConfigError(
            f"nothing to do: no reference frame with a scan in {','.join(chosen)} (local map of "
            f"{lm.n_prev} previous and {lm.n_next} next scans, edge policy {lm.edge_policy})"
        )
    return shards, counts


def rows_written(table_roots: Mapping[str, str | Path], sequences: Sequence[str]) -> int:
    """Covariance and failure rows of ``sequences`` in the tables now: a run's progress, read
    from what its workers committed (wherever they run). A read that meets a commit in progress
    counts 0 for that table."""
    import pyarrow.dataset as pads

    n = 0
    for name in ("covariances", "failures"):
        with contextlib.suppress(NeucovError):
            n += tables.read(
                table_roots[name], name, ["frame"], pads.field("sequence").isin(list(sequences))
            ).num_rows
    return n


def _span(frames: Sequence[int]) -> str:
    return f"{min(frames)}..{max(frames)}" if frames else "none"


def plan_generation(
    dataset_candidates: Mapping[str, Sequence[int]],
    cfg: NeucovConfig,
    requested: Mapping[str, Sequence[int] | None] | None = None,
    stored: Mapping[str, Sequence[int]] | None = None,
    taken: frozenset[str] = frozenset(),
) -> tuple[list[Shard], dict[str, int]]:
    """Select train/val/test frames and cut the requested ones into shards.

    The split plan is drawn over `dataset_candidates`, every candidate frame of every sequence of
    the dataset, never over what one run asks for: the split of a frame depends only on the
    dataset and the split settings (which are in the config hash), so runs over different frame
    ranges, sequences or shard sizes agree. `requested` maps the sequences of this run to the
    frames asked for explicitly (processed all, those outside the plan with split "unassigned")
    or to None (the plan's frames); by default every sequence, the plan's frames.
    `stored`: the candidates the config's plan was first drawn over, when the tables hold one;
    the plan is then that plan, grown by its rule (SplitPlanError for requested frames that no
    rule places). Returns the shards and the counts per split of the whole plan.
    """
    from neucov.generation.splits import plan_splits, stored_plan

    lm = cfg.local_map
    if requested is None:
        requested = dict.fromkeys(dataset_candidates)
    if stored is None:
        plan = plan_splits(dataset_candidates, cfg.split, lm.n_prev, lm.n_next)
    else:
        plan, unplaced = stored_plan(stored, dataset_candidates, cfg.split, lm.n_prev, lm.n_next)
        asked = {
            seq: [f for f in unplaced.get(seq, []) if frames is None or f in set(frames)]
            for seq, frames in requested.items()
        }
        asked = {seq: frames for seq, frames in asked.items() if frames}
        if asked:
            raise _unplaced_error(cfg, stored, asked, taken)
    shards: list[Shard] = []
    for seq, asked in requested.items():
        if asked is None:
            chosen = sorted(f for (s, f) in plan.assignment if s == seq)
        else:  # every frame asked for; those the plan leaves out are recorded as such
            chosen = sorted({int(f) for f in asked})
        for i in range(0, len(chosen), cfg.generation.shard_size):
            frames_i = tuple(chosen[i : i + cfg.generation.shard_size])
            splits_i = tuple(plan.assignment.get((seq, f), UNASSIGNED) for f in frames_i)
            shards.append(Shard(seq, frames_i, splits_i))
    check_size(cfg, sum(len(s.frames) for s in shards))
    return shards, plan.counts


def _configs(table_roots: Mapping[str, str | Path]) -> list[dict]:
    """The rows of the configs table (one per config hash); [] without a table."""
    return tables.read(table_roots["configs"], "configs").to_pylist()


def _runs(frames: Sequence[int]) -> str:
    """Frames as inclusive runs: 0..29, 31, 40..44."""
    import json

    from neucov.generation.splits import encode_candidates

    runs = json.loads(encode_candidates({"s": frames}))["candidates"]["s"]
    return ", ".join(f"{a}..{b}" if b > a else str(a) for a, b in runs)


def _free_seed(cfg: NeucovConfig, taken: frozenset[str]) -> int:
    """The first split seed after this config's whose config hash has no rows yet."""
    seed = cfg.split.seed + 1
    while True:
        other = cfg.model_copy(update={"split": cfg.split.model_copy(update={"seed": seed})})
        if other.result_hash() not in taken:
            return seed
        seed += 1


def _unplaced_error(
    cfg: NeucovConfig,
    stored: Mapping[str, Sequence[int]],
    asked: Mapping[str, Sequence[int]],
    taken: frozenset[str],
):
    from neucov.generation.splits import SplitPlanError

    seed = _free_seed(cfg, taken)
    joined = "; ".join(f"sequence {s} frames {_runs(f)}" for s, f in sorted(asked.items()))
    planned = "; ".join(f"{s}: {_runs(f)}" for s, f in sorted(stored.items()) if f)
    return SplitPlanError(
        f"{joined} joined the dataset after the split plan of config {cfg.result_hash()} "
        f"(profile {cfg.profile}, split mode {cfg.split.mode}) was drawn over frames {planned}; "
        f"that mode cannot place new frames without moving frames between splits (only whole "
        "sequences held out by name, split.mode=sequence with val_sequences/test_sequences, "
        f"grow by their listing). Generate the planned sequences only (-s "
        f"{' -s '.join(s for s in sorted(stored) if stored[s])}), or draw a new plan over the "
        f"grown dataset under a new config hash, every frame generated again and the rows of "
        f"config {cfg.result_hash()} kept: --set split.seed={seed}",
        replan=f"split.seed={seed}",
    )


def check_test_drives(table_roots: Mapping[str, str | Path], cfg: NeucovConfig) -> None:
    """Pre-registration: a profile's held-out test drives (split.test_sequences) are fixed by
    its first rows. Raises SplitPlanError when the covariances table holds rows of a config of
    the same profile whose test_sequences differ from this run's, naming both lists."""
    import json

    from neucov.generation.splits import SplitPlanError

    mine = [str(s) for s in cfg.split.test_sequences]
    others = {}
    for row in _configs(table_roots):
        if row["profile"] != cfg.profile or row["config_hash"] == cfg.result_hash():
            continue
        theirs = json.loads(row["config"]).get("split", {}).get("test_sequences", [])
        if [str(s) for s in theirs] != mine:
            others[row["config_hash"]] = [str(s) for s in theirs]
    if not others:
        return
    import pyarrow.dataset as pads

    with_rows = set(
        tables.read(
            table_roots["covariances"],
            "covariances",
            ["config_hash"],
            pads.field("config_hash").isin(sorted(others)),
        )["config_hash"].to_pylist()
    )
    clash = {h: others[h] for h in sorted(with_rows)}
    if clash:
        h, theirs = next(iter(clash.items()))
        raise SplitPlanError(
            f"profile {cfg.profile!r} has rows in {table_roots['covariances']} made with test "
            f"drives split.test_sequences={theirs} (config {h}"
            + (f" and {len(clash) - 1} more" if len(clash) > 1 else "")
            + f"); this run's are {mine}. A profile's test drives are fixed once rows exist for "
            "it. To hold out other drives, start a new dataset: another data root "
            "(--data-root NEW) or tables root (NEUCOV_TABLES_ROOT=NEW)"
        )


def check_rows_agree(
    table_roots: Mapping[str, str | Path], cfg: NeucovConfig, shards: Sequence[Shard]
) -> None:
    """Refuse a plan whose split of a frame differs from the split of that frame's row already
    in the table for the same config hash (rows made before the plan was stored with them)."""
    import pyarrow.dataset as pads

    from neucov.generation.splits import SplitPlanError

    wanted = {(s.sequence, f): sp for s in shards for f, sp in zip(s.frames, s.splits, strict=True)}
    if not wanted:  # no frame to place (an empty isin list has no type to compare with)
        return
    rows = tables.read(
        table_roots["covariances"],
        "covariances",
        ["sequence", "frame", "split"],
        (pads.field("config_hash") == cfg.result_hash())
        & pads.field("sequence").isin(sorted({s.sequence for s in shards})),
    ).to_pylist()
    bad = sorted(
        (r["sequence"], r["frame"], r["split"], wanted[key])
        for r in rows
        if (key := (r["sequence"], r["frame"])) in wanted and wanted[key] != r["split"]
    )
    if bad:
        seed = _free_seed(cfg, frozenset(r["config_hash"] for r in _configs(table_roots)))
        shown = ", ".join(f"{s}:{f} {a} -> {b}" for s, f, a, b in bad[:5])
        raise SplitPlanError(
            f"{len(bad)} row(s) of config {cfg.result_hash()} in {table_roots['covariances']} "
            f"have another split than this run's plan gives them ({shown}"
            + (", ..." if len(bad) > 5 else "")
            + "): the dataset's frames changed since those rows were written. Draw a new plan "
            f"under a new config hash (the rows of config {cfg.result_hash()} stay): "
            f"--set split.seed={seed}",
            replan=f"split.seed={seed}",
        )


def record_split_plan(
    table_roots: Mapping[str, str | Path], cfg: NeucovConfig, candidates, **meta
) -> None:
    """Store the split plan with the config (its configs row, written once: the first run's
    plan is the one kept): the candidates it is drawn over, from which it is recomputed."""
    from neucov.generation.splits import encode_candidates

    if any(r["config_hash"] == cfg.result_hash() for r in _configs(table_roots)):
        return  # written once: no empty commit on every re-run
    record_config(table_roots, cfg, split_plan=encode_candidates(candidates), **meta)


#: Trials per scan beyond which a run is refused (a mistake, not a dataset).
MAX_TRIALS_PER_SCAN = 100_000
#: Bytes per stored trial row (measured: about 1.3 KB in memory before a write).
TRIAL_ROW_BYTES = 1300
#: Seconds per trial per core used for the estimate (measured on KITTI, BENCHMARKS.md).
SECONDS_PER_TRIAL = {"open3d": 0.3, "fast": 0.03}


def check_size(cfg: NeucovConfig, n_scans: int) -> None:
    """Refuse absurd trial counts, with the time and memory they would need."""
    n = cfg.perturbation.n_trials
    if n <= MAX_TRIALS_PER_SCAN:
        return
    hours = n * max(n_scans, 1) * SECONDS_PER_TRIAL[cfg.icp.engine] / 3600
    gib = n * TRIAL_ROW_BYTES / 2**30
    raise ConfigError(
        f"perturbation.n_trials={n} is above the limit of {MAX_TRIALS_PER_SCAN} per scan: "
        f"{max(n_scans, 1)} scan(s) would take about {hours:,.0f} core-hours with the "
        f"{cfg.icp.engine} engine, and each scan's {n} trial rows about {gib:.1f} GiB "
        "before they are written (the paper uses 1000)"
    )


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _failure_row(
    frame: int, stage: str, exc: BaseException, cfg_hash: str, engine: str, inputs: str
) -> dict:
    return {
        "frame": frame,
        "stage": stage,
        "error": type(exc).__name__,
        "message": str(exc),
        "engine": engine,
        "config_hash": cfg_hash,
        "inputs_hash": inputs,
        "attempts": 1,
        "created_at": _now(),
        "resolved_at": None,
    }


def inputs_hash(reader: SequenceReader, frame: int, available: Sequence[int], cfg) -> str:
    """Fingerprint of what a frame's row is built from: the bytes and poses of the reference
    scan and of every scan of its local-map window. A changed input changes it."""
    from neucov.config import stable_hash
    from neucov.generation.localmap import local_map_frames

    lm = cfg.local_map
    window = local_map_frames(frame, available, lm.n_prev, lm.n_next, lm.edge_policy) or []
    parts = []
    for f in [frame, *window]:
        pose = np.asarray(reader.pose(f), dtype=np.float64)
        parts.append([f, scan_fingerprint(reader, f), pose.round(12).tolist()])
    return stable_hash(parts)


def scan_fingerprint(reader: SequenceReader, frame: int) -> str:
    """A content hash of one scan's file (cached on the reader by path, size and mtime)."""
    import hashlib
    import stat

    path_of = getattr(reader, "scan_path", None)
    if path_of is None:  # a reader without files: hash the points it returns
        try:
            points = reader.scan(frame).points_velo
        except DataError:
            return "unreadable"
        return hashlib.blake2b(np.ascontiguousarray(points).tobytes(), digest_size=8).hexdigest()
    path = Path(path_of(frame))
    try:
        st = path.stat()
    except OSError:
        return "missing"
    if not stat.S_ISREG(st.st_mode):  # a FIFO would block read_bytes for ever
        return "not-a-file"
    key = (str(path), st.st_size, st.st_mtime_ns)
    cache = _FINGERPRINTS
    if key not in cache:
        cache[key] = hashlib.blake2b(path.read_bytes(), digest_size=8).hexdigest()
    return cache[key]


_FINGERPRINTS: dict[tuple[str, int, int], str] = {}


_blas_lock = threading.Lock()
_blas_users = 0
_blas_limits = None


@contextlib.contextmanager
def one_blas_thread():
    """BLAS on one thread while a frame is processed: its matrix products are (N, 3) x (3, 3)
    transforms, which a threaded OpenBLAS runs up to 8x slower when the ICP kernel's OpenMP
    threads (or other workers) hold the cores (BENCHMARKS.md). The Monte Carlo covariance is
    unchanged bit for bit; the closed forms' J^T J products, whose inner dimension a threaded
    BLAS splits across threads, change in the last bit (<= 1e-15 relative) and no longer depend
    on the machine's core count.

    BLAS limits are per process, so the limit is shared: it is set when the first frame of the
    process enters and restored when the last one leaves. (Each frame setting and restoring its
    own let one shard thread's finished frame hand BLAS its threads back while another thread's
    frame was computing its closed forms: 1 of 1080 study scans had its Hessian at the ICP result
    differ in the last bit between two runs of the same code.) With the threads task runner the
    last frame out is often not the first one in, and OpenBLAS does not always honour a count
    set back from another thread, so BLAS may stay at one thread after overlapping frames, as it
    did under the per-frame limit."""
    global _blas_users, _blas_limits
    from threadpoolctl import threadpool_limits

    with _blas_lock:
        if _blas_users == 0:
            _blas_limits = threadpool_limits(limits=1, user_api="blas")
        _blas_users += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_users -= 1
            if _blas_users == 0:
                _blas_limits.restore_original_limits()
                _blas_limits = None


def process_frame(
    frame: int,
    builder: ProblemBuilder,
    cfg: NeucovConfig,
    engine: IcpEngine,
) -> tuple[dict, list[dict]]:
    """One reference scan: local map, trials, covariance, baselines. Returns the covariance row
    (without split) and the trial rows. Raises on failure; `stage` is set on the exception."""
    from neucov.generation import closed_forms as baselines
    from neucov.generation import montecarlo, perturb
    from neucov.generation.regrid import regrid_covariance, regrid_offsets

    lm_cfg, pt_cfg = cfg.local_map, cfg.perturbation
    t_frame = time.perf_counter()
    stage = "load"
    try:
        if builder.scan(frame) is None:
            raise builder.errors[frame]
        stage = "local_map"
        # Draw 0 is the prior map the filter uses: its map, closed forms and first trial are
        # what a deployed system has; further draws only widen the Monte Carlo over map error.
        built = [builder.build(frame, draw) for draw in range(lm_cfg.map_draws)]
        problem, lmap, scan_reduced = (
            built[0].problem,
            built[0].local_map,
            built[0].problem.scan_points,
        )
        stage = "icp"
        xi_init = perturb.sample_perturbations(
            cfg.seed,
            builder.reader.sequence,
            frame,
            pt_cfg.n_trials,
            pt_cfg.sigma_m,
            pt_cfg.sigma_deg,
        )
        t0 = time.perf_counter()
        mc = montecarlo.run_trials(
            [b.problem for b in built],
            engine,
            xi_init,
            off_m=pt_cfg.wrong_minimum_m,
            off_deg=pt_cfg.wrong_minimum_deg,
        )
        seconds = time.perf_counter() - t0
        stage = "baselines"
        T_gt = np.eye(4)
        cov_hessian = baselines.hessian_covariance(problem, T_gt, cfg.icp.max_correspondence_m)
        cov_censi = baselines.censi_covariance(problem, T_gt, cfg.icp.max_correspondence_m)
        # As a deployed system has them: at the pose ICP returned from the first trial's start
        # (a draw of the regime's start law), never at the ground truth it does not know.
        T_icp = baselines.icp_result_pose(mc.xi_err[0])
        cov_hessian_icp = baselines.hessian_covariance(problem, T_icp, cfg.icp.max_correspondence_m)
        cov_censi_icp = baselines.censi_covariance(problem, T_icp, cfg.icp.max_correspondence_m)
        cov_regrid_icp = None
        if lm_cfg.grid_shifts:
            stage = "regrid"
            offsets = regrid_offsets(builder, frame, T_icp, engine, lm_cfg.grid_shifts, cfg.seed)
            cov_regrid_icp = regrid_covariance(offsets)
    except Exception as exc:
        exc.neucov_stage = stage  # type: ignore[attr-defined]
        raise
    est = mc.estimate
    cfg_hash = cfg.result_hash()
    inputs = inputs_hash(builder.reader, frame, builder.available, cfg)
    row = {
        "frame": frame,
        "n_trials": est.n_trials,
        "cov": est.cov,
        "mean": est.mean,
        "cov_centered": est.cov_centered,
        "cov_hessian": np.asarray(cov_hessian.cov),
        "cov_censi": np.asarray(cov_censi.cov),
        "cov_hessian_icp": np.asarray(cov_hessian_icp.cov),
        "cov_censi_icp": np.asarray(cov_censi_icp.cov),
        "cov_regrid_icp": cov_regrid_icp,
        "regime": pt_cfg.regime,
        "cov_converged": est.cov_converged,
        "n_converged": est.n_converged,
        "p_wrong_minimum": est.p_wrong_minimum,
        "n_scan_points": len(scan_reduced),
        "n_map_points": len(lmap.points),
        "n_map_scans": lmap.n_scans_used,
        "edge_policy": lm_cfg.edge_policy,
        "partial_map": lmap.partial,
        "frac_off": est.frac_off,
        "mean_fitness": est.mean_fitness,
        "mean_inlier_rmse": float(np.mean(mc.inlier_rmse)),
        "mean_iterations": est.mean_iterations,
        "engine": engine.name,
        "config_hash": cfg_hash,
        "inputs_hash": inputs,
        "engine_backend": getattr(engine, "backend_name", engine.name),
        "seconds": seconds,
        "frame_seconds": time.perf_counter() - t_frame,
        "created_at": _now(),
    }
    trials = (
        [
            {
                "frame": frame,
                "trial": i,
                "xi_init": mc.xi_init[i],
                "xi_err": mc.xi_err[i],
                "fitness": float(mc.fitness[i]),
                "inlier_rmse": float(mc.inlier_rmse[i]),
                "iterations": int(mc.iterations[i]),
                "engine": engine.name,
                "config_hash": cfg_hash,
                "inputs_hash": inputs,
            }
            for i in range(len(xi_init))
        ]
        if cfg.generation.store_trials
        else []
    )
    return row, trials


@dataclass
class _Buffers:
    """Rows waiting to be written; flushed when the trial rows pass a bound, so memory stays
    bounded whatever the shard size and trial count."""

    rows: dict[str, list[dict]] = field(default_factory=lambda: {n: [] for n in TABLES})

    def n_trial_rows(self) -> int:
        return len(self.rows["trials"])

    def clear(self) -> None:
        for v in self.rows.values():
            v.clear()


#: Trial rows held before a write (about 65 MB at 1.3 KB a row).
FLUSH_TRIAL_ROWS = 50_000


@dataclass(frozen=True)
class FrameStatus:
    """What the tables hold for one configuration and engine in one sequence."""

    done: dict[int, str]  # frame -> inputs_hash of its covariance row
    split: dict[int, str]  # frame -> split of its covariance row
    failed: dict[int, str]  # unresolved failures: frame -> inputs_hash
    cause: dict[int, str] = field(default_factory=dict)  # failed frame -> "(stage) error: msg"


def frame_status(
    table_roots: Mapping[str, str | Path], sequence: str, cfg_hash: str, engine: str
) -> FrameStatus:
    """Done frames (with their inputs and split) and unresolved failures of one sequence."""
    import pyarrow.dataset as pads

    match = (
        (pads.field("sequence") == sequence)
        & (pads.field("config_hash") == cfg_hash)
        & (pads.field("engine") == engine)
    )
    cov = tables.read(
        table_roots["covariances"], "covariances", ["frame", "inputs_hash", "split"], match
    ).to_pylist()
    fail = tables.read(
        table_roots["failures"],
        "failures",
        ["frame", "inputs_hash", "stage", "error", "message"],
        match & pads.field("resolved_at").is_null(),
    ).to_pylist()
    return FrameStatus(
        done={r["frame"]: r["inputs_hash"] for r in cov},
        split={r["frame"]: r["split"] for r in cov},
        failed={r["frame"]: r["inputs_hash"] for r in fail},
        cause={r["frame"]: f"({r['stage']}) {r['error']}: {r['message']}" for r in fail},
    )


def is_stale(row_inputs: str | None, now: str) -> bool:
    """Whether a row built from the inputs fingerprinted `row_inputs` no longer matches its
    inputs on disk (`now`). A row without a fingerprint cannot be checked: it counts as stale,
    so it is built again rather than trusted."""
    return row_inputs != now


def record_config(
    table_roots: Mapping[str, str | Path],
    cfg: NeucovConfig,
    split_plan: str | None = None,
    **meta,
) -> None:
    """One row per config hash in the configs table: the configuration, who ran it, and the
    split plan (:func:`record_split_plan`); the first row of a hash is kept."""
    import json

    cfg_hash = cfg.result_hash()
    prov = tables.provenance(**meta)
    row = {
        "config_hash": cfg_hash,
        "profile": cfg.profile,
        "config": cfg.model_dump_json(),
        "provenance": json.dumps(prov, sort_keys=True),
        "created_at": _now(),
        "split_plan": split_plan,
    }
    tables.write(table_roots["configs"], "configs", tables.to_table("configs", [row]), meta)


@dataclass(frozen=True)
class DryRun:
    """What a run would do: its shards, what the tables already hold, and how long the rest
    would take at the throughput measured on rows already written (or an estimate)."""

    shards: list[Shard]
    done: dict[str, int]
    failed: dict[str, int]
    todo: int
    seconds_per_scan: float
    rate_source: str
    parallel: int
    stale: dict[str, int] = field(default_factory=dict)

    @property
    def eta_s(self) -> float:
        return self.todo * self.seconds_per_scan / max(self.parallel, 1)

    def markdown(self) -> str:
        lines = [
            "| sequence | shards | frames | already done | failed (skipped) |",
            "|---|---|---|---|---|",
        ]
        for seq in sorted({s.sequence for s in self.shards}):
            mine = [s for s in self.shards if s.sequence == seq]
            lines.append(
                f"| {seq} | {len(mine)} | {sum(len(s.frames) for s in mine)} | "
                f"{self.done.get(seq, 0)} | {self.failed.get(seq, 0)} |"
            )
        n_stale = sum(self.stale.values())
        if n_stale:
            lines += ["", f"{n_stale} stale row(s) will be rebuilt (their inputs changed since)"]
        h = self.eta_s / 3600
        lines += [
            "",
            f"to do: {self.todo} scans; {self.seconds_per_scan:.1f} s per scan ({self.rate_source})"
            f", {self.parallel} in parallel: about {h:.2f} h ({self.eta_s:.0f} s)",
        ]
        return "\n".join(lines)


def dry_run(
    shards: Sequence[Shard],
    cfg: NeucovConfig,
    table_roots: Mapping[str, str | Path],
    retry_failed: bool = False,
    readers: Mapping[str, SequenceReader] | None = None,
    rebuild_stale: bool = True,
) -> DryRun:
    """The plan of a run and its ETA, without running anything (or writing anything). With
    `readers`, the rows whose inputs changed since (stale, rebuilt by the run unless
    `rebuild_stale` is False) are counted: that reads and hashes every scan of their maps."""
    import pyarrow.dataset as pads

    cfg_hash, engine = cfg.result_hash(), engine_name(cfg.icp)
    done: dict[str, int] = {}
    failed: dict[str, int] = {}
    stale: dict[str, int] = {}
    todo = 0
    for seq in sorted({s.sequence for s in shards}):
        status = frame_status(table_roots, seq, cfg_hash, engine)
        frames = [f for s in shards if s.sequence == seq for f in s.frames]
        stale[seq] = 0
        skipped_failures = [f for f in frames if f in status.failed and not retry_failed]
        if readers is not None and seq in readers:
            reader = readers[seq]
            available = [f for f in reader.frames if reader.has_scan(f)]

            def now(f: int) -> str:
                try:
                    return inputs_hash(reader, f, available, cfg)  # noqa: B023
                except Exception:
                    return "unknown"

            if rebuild_stale:
                stale[seq] = sum(
                    is_stale(status.done[f], now(f)) for f in frames if f in status.done
                )
            # A failure whose inputs changed since is retried.
            skipped_failures = [f for f in skipped_failures if status.failed[f] == now(f)]
        done[seq] = sum(f in status.done for f in frames) - stale[seq]
        failed[seq] = len(skipped_failures)
        todo += len(frames) - done[seq] - failed[seq]
    rows = tables.read(
        table_roots["covariances"],
        "covariances",
        ["config_hash", "n_trials", "seconds", "frame_seconds"],
        filter=(pads.field("engine") == engine),
    ).to_pylist()
    n = cfg.perturbation.n_trials
    per_scan, source = None, ""
    if rows:
        same = [r for r in rows if r["config_hash"] == cfg_hash]
        pool = same or rows
        secs = [(r.get("frame_seconds") or r["seconds"]) * n / max(r["n_trials"], 1) for r in pool]
        per_scan = float(np.median(secs))
        which = "this configuration" if same else f"other {engine} configurations, scaled"
        source = f"median of {len(pool)} scans of {which}"
    if per_scan is None:
        maps = cfg.local_map.map_draws
        per_scan = n * SECONDS_PER_TRIAL[engine] + 5.0 * maps
        source = (
            f"no rows yet: estimate for paper-size KITTI scans, {SECONDS_PER_TRIAL[engine]} s per "
            f"trial + 5 s per map, {maps} map{'s' if maps > 1 else ''} per scan; smaller scans "
            "take less, and the shards' logged times are measured"
        )
    gen = cfg.generation
    parallel = 1 if gen.task_runner == "sequential" else gen.max_workers
    return DryRun(list(shards), done, failed, todo, per_scan, source, parallel, stale)


def stale_rows(
    readers: Mapping[str, SequenceReader], table_roots: Mapping[str, str | Path]
) -> list[dict]:
    """Covariance rows whose inputs (scans and poses of their window) changed since they were
    written, for the sequences `readers` hold. Each row's window is that of its own config."""
    from neucov.config import NeucovConfig

    configs = {
        r["config_hash"]: NeucovConfig.model_validate_json(r["config"])
        for r in tables.read(table_roots["configs"], "configs").to_pylist()
    }
    rows = tables.read(
        table_roots["covariances"],
        "covariances",
        ["sequence", "frame", "config_hash", "engine", "inputs_hash"],
    ).to_pylist()
    stale = []
    available = {s: [f for f in r.frames if r.has_scan(f)] for s, r in readers.items()}
    for row in rows:
        reader, cfg = readers.get(row["sequence"]), configs.get(row["config_hash"])
        if reader is None or cfg is None:
            continue
        try:
            now = inputs_hash(reader, row["frame"], available[row["sequence"]], cfg)
        except DataError:
            now = "unreadable"
        if now != row["inputs_hash"]:
            stale.append(row)
    return stale


def process_shard(
    reader: SequenceReader,
    shard: Shard,
    cfg: NeucovConfig,
    table_roots: Mapping[str, str | Path],
    engine: IcpEngine | None = None,
    progress: Callable[[int], None] | None = None,
    retry_failed: bool = False,
    rebuild_stale: bool = True,
) -> ShardReport:
    """Run one shard and merge its rows into the tables.

    Skipped: frames whose covariance row exists for this config hash and engine and was built
    from the inputs on disk now, and frames with an unresolved failure built from the same
    inputs (unless `retry_failed`); a failure whose inputs changed since is retried. A row whose
    inputs changed (a scan of its local map or the reference scan fixed, replaced or damaged
    since, or a pose changed) is stale: it is built again and replaces the old row and its
    trials (unless `rebuild_stale` is False); the old version stays in the tables' history.
    Rows are written in bounded batches, trials first, so a kill loses at most one batch and a
    re-run finishes it without duplicates or gaps. A frame that succeeds marks its earlier
    failure resolved.
    """
    t0 = time.perf_counter()
    engine = engine or make_engine(cfg.icp, cfg.generation.icp_threads)
    cfg_hash = cfg.result_hash()
    available = [f for f in reader.frames if reader.has_scan(f)]
    status = frame_status(table_roots, shard.sequence, cfg_hash, engine.name)
    _check_split_plan(shard, status, cfg_hash)
    todo = []
    rebuilt = 0
    known_failures: list[str] = []

    def now(f: int) -> str:
        try:
            return inputs_hash(reader, f, available, cfg)
        except Exception:  # the frame's pose itself may be what is broken
            return "unknown"

    for f, s in zip(shard.frames, shard.splits, strict=True):
        if f in status.done:
            if not rebuild_stale or not is_stale(status.done[f], now(f)):
                continue
            log.info(
                "sequence %s frame %d: its inputs changed since its row was written; rebuilding",
                shard.sequence,
                f,
            )
            rebuilt += 1
        elif f in status.failed and not retry_failed:
            if status.failed[f] == now(f):
                known_failures.append(f"{f} {status.cause.get(f, '')}".strip())
                continue
            log.info(
                "sequence %s frame %d: inputs changed since it failed; retrying", shard.sequence, f
            )
        todo.append((f, s))
    meta = {
        "config_hash": cfg_hash,
        "engine": engine.name,
        "engine_backend": getattr(engine, "backend_name", engine.name),
        "sequence": shard.sequence,
        "shard": shard.shard_id,
    }
    if todo:
        record_config(table_roots, cfg, **meta)
    builder = ProblemBuilder(reader, cfg.local_map, cfg.seed, available)
    buf = _Buffers()
    counts = {"done": 0, "failed": 0}
    failures: list[str] = []

    def flush() -> None:
        _write_rows(table_roots, shard.sequence, buf, status, meta)
        buf.clear()

    for frame, split in todo:
        try:
            with one_blas_thread():
                row, trials = run_frame(process_frame, frame, builder, cfg, engine)
            row["split"] = split
            buf.rows["covariances"].append(row)
            buf.rows["trials"].extend(trials)
            counts["done"] += 1
        except Exception as exc:
            stage = getattr(exc, "neucov_stage", "unknown")
            log.error(
                "sequence %s frame %d failed at %s: %s: %s",
                shard.sequence,
                frame,
                stage,
                type(exc).__name__,
                exc,
            )
            log.debug("sequence %s frame %d:\n%s", shard.sequence, frame, traceback.format_exc())
            buf.rows["failures"].append(
                _failure_row(frame, stage, exc, cfg_hash, engine.name, now(frame))
            )
            counts["failed"] += 1
            failures.append(f"{frame} ({stage}) {type(exc).__name__}: {exc}")
        if progress:
            progress(1)
        if buf.n_trial_rows() >= FLUSH_TRIAL_ROWS:
            flush()
    flush()
    return ShardReport(
        sequence=shard.sequence,
        shard_id=shard.shard_id,
        done=counts["done"],
        failed=counts["failed"],
        skipped=len(shard.frames) - len(todo),
        trials=counts["done"] * cfg.perturbation.n_trials,
        seconds=time.perf_counter() - t0,
        failures=tuple(failures),
        rebuilt=rebuilt,
        known_failures=tuple(known_failures),
    )


def _check_split_plan(shard: Shard, status: FrameStatus, cfg_hash: str) -> None:
    """Refuse to add rows whose split disagrees with the rows already there for the same hash
    (the dataset's frames changed since, so the plan drawn over them did too)."""
    from neucov.generation.splits import SplitPlanError

    for f, s in zip(shard.frames, shard.splits, strict=True):
        if f in status.split and status.split[f] != s:
            raise SplitPlanError(
                f"sequence {shard.sequence} frame {f}: the table has it in split "
                f"{status.split[f]!r} for config {cfg_hash}, this run's plan puts it in {s!r}: the "
                "dataset's frames changed since those rows were written; use another split.seed "
                "to draw a new plan"
            )


def _write_rows(
    table_roots: Mapping[str, str | Path],
    sequence: str,
    buf: _Buffers,
    status: FrameStatus,
    meta: Mapping[str, str],
) -> None:
    """Trials, then failures, then covariances: a frame counts as done once its covariance row
    is committed, so a kill between two writes leaves trials that the re-run's merge keeps."""
    for name in ("trials", "failures", "covariances"):
        rows = buf.rows[name]
        if rows:
            tables.write(table_roots[name], name, tables.to_table(name, rows, sequence), meta)
    resolved = [r["frame"] for r in buf.rows["covariances"] if r["frame"] in status.failed]
    if resolved:
        tables.update(
            table_roots["failures"],
            "failures",
            f"sequence = '{sequence}' AND config_hash = '{meta['config_hash']}' "
            f"AND engine = '{meta['engine']}' AND frame IN ({', '.join(map(str, resolved))})",
            {"resolved_at": _now()},
            **meta,
        )
