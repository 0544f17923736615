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

import datetime as dt
import logging
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from neucov import tables
from neucov.config import NeucovConfig
from neucov.datasets.base import SequenceReader
from neucov.errors import DataError
from neucov.icp.base import IcpEngine, IcpProblem

log = logging.getLogger(__name__)

TABLES = ("covariances", "trials", "failures")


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
    files: tuple[str, ...] = ()
    failures: tuple[str, ...] = field(default_factory=tuple)


def candidate_frames(
    reader: SequenceReader,
    frame_range: tuple[int, int] | None,
    n_prev: int,
    n_next: int,
    edge_policy: str,
) -> list[int]:
    """Frames with a scan, inside the optional inclusive range, that the edge policy keeps."""
    from neucov.localmap import local_map_frames

    available = [f for f in reader.frames if reader.has_scan(f)]
    lo, hi = frame_range if frame_range else (min(available), max(available))
    return [
        f
        for f in available
        if lo <= f <= hi and local_map_frames(f, available, n_prev, n_next, edge_policy) is not None
    ]


def plan_generation(
    candidates: Mapping[str, Sequence[int]], cfg: NeucovConfig
) -> tuple[list[Shard], dict[str, int]]:
    """Select train/val/test frames among the candidates and cut them into shards.

    Returns the shards and the counts per split actually used.
    """
    from neucov.splits import plan_splits

    plan = plan_splits(candidates, cfg.split, cfg.local_map.n_prev, cfg.local_map.n_next)
    shards: list[Shard] = []
    for seq in candidates:
        chosen = sorted(f for (s, f) in plan.assignment if s == seq)
        for i in range(0, len(chosen), cfg.generation.shard_size):
            frames = tuple(chosen[i : i + cfg.generation.shard_size])
            shards.append(Shard(seq, frames, tuple(plan.assignment[(seq, f)] for f in frames)))
    return shards, plan.counts


def make_engine(cfg: NeucovConfig) -> IcpEngine:
    """The ICP engine the configuration names (the only place that reads cfg.icp)."""
    from neucov.icp.base import IcpParams

    params = IcpParams(
        max_correspondence_m=cfg.icp.max_correspondence_m,
        max_iterations=cfg.icp.max_iterations,
        relative_fitness=cfg.icp.relative_fitness,
        relative_rmse=cfg.icp.relative_rmse,
    )
    if cfg.icp.engine == "open3d":
        from neucov.icp.open3d_engine import Open3dEngine, set_open3d_threads

        set_open3d_threads(cfg.generation.icp_threads)
        return Open3dEngine(params)
    from neucov.icp.fast_engine import FastEngine

    return FastEngine(params, n_threads=cfg.generation.icp_threads)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _failure_row(frame: int, stage: str, exc: BaseException, cfg_hash: str, engine: str) -> dict:
    return {
        "frame": frame,
        "stage": stage,
        "error": type(exc).__name__,
        "message": str(exc),
        "engine": engine,
        "config_hash": cfg_hash,
        "created_at": _now(),
    }


class _ScanCache:
    """Loads each scan of a shard once; a scan that cannot be read is remembered as such."""

    def __init__(self, reader: SequenceReader):
        self.reader = reader
        self.points: dict[int, np.ndarray] = {}
        self.errors: dict[int, Exception] = {}

    def get(self, frame: int) -> np.ndarray | None:
        if frame not in self.points and frame not in self.errors:
            try:
                self.points[frame] = self.reader.scan(frame).points_velo
            except DataError as exc:
                log.warning("%s", exc)
                self.errors[frame] = exc
        return self.points.get(frame)


def process_frame(
    frame: int,
    cache: _ScanCache,
    available: Sequence[int],
    cfg: NeucovConfig,
    engine: IcpEngine,
) -> tuple[dict, list[dict]]:
    """One reference scan: local map, trials, covariance, baselines. Returns the covariance row
    (without split) and the trial rows. Raises on failure; `stage` is set on the exception."""
    from neucov import baselines, localmap, montecarlo, perturb

    lm_cfg, pt_cfg = cfg.local_map, cfg.perturbation
    stage = "load"
    try:
        scan = cache.get(frame)
        if scan is None:
            raise cache.errors[frame]
        stage = "local_map"
        neighbours = localmap.local_map_frames(
            frame, available, lm_cfg.n_prev, lm_cfg.n_next, lm_cfg.edge_policy
        )
        scans = {f: p for f in neighbours if (p := cache.get(f)) is not None}
        if not scans:
            raise DataError("no readable neighbour scan for the local map", frame=frame)
        # The prior map: neighbours at their mapping poses (ground truth unless the map is
        # built from a noisy trajectory), anchored at scan k's true pose.
        poses = {
            f: localmap.mapping_pose(
                cache.reader.pose(f), cfg.seed, cache.reader.sequence, f,
                lm_cfg.pose_noise_m, np.deg2rad(lm_cfg.pose_noise_deg),
            )
            for f in scans
        }  # fmt: skip
        poses[frame] = cache.reader.pose(frame)
        lmap = localmap.build_local_map(
            frame,
            scans,
            poses,
            list(scans),
            lm_cfg.map_voxel_m,
            lm_cfg.normal_radius_m,
            lm_cfg.normal_max_nn,
            edge_policy=lm_cfg.edge_policy,
            n_requested=lm_cfg.n_prev + lm_cfg.n_next,
        )
        scan_reduced = localmap.voxel_down_sample(scan, lm_cfg.scan_voxel_m)
        problem = IcpProblem(scan_reduced, lmap.points, lmap.normals)
        stage = "icp"
        xi_init = perturb.sample_perturbations(
            cfg.seed,
            cache.reader.sequence,
            frame,
            pt_cfg.n_trials,
            pt_cfg.sigma_m,
            pt_cfg.sigma_deg,
        )
        t0 = time.perf_counter()
        mc = montecarlo.run_trials(
            problem,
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
    except Exception as exc:
        exc.neucov_stage = stage  # type: ignore[attr-defined]
        raise
    est = mc.estimate
    cfg_hash = cfg.result_hash()
    row = {
        "frame": frame,
        "n_trials": est.n_trials,
        "cov": est.cov,
        "mean": est.mean,
        "cov_centered": est.cov_centered,
        "cov_hessian": np.asarray(cov_hessian.cov),
        "cov_censi": np.asarray(cov_censi.cov),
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
        "seconds": seconds,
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
            }
            for i in range(len(xi_init))
        ]
        if cfg.generation.store_trials
        else []
    )
    return row, trials


def process_shard(
    reader: SequenceReader,
    shard: Shard,
    cfg: NeucovConfig,
    table_roots: Mapping[str, Path],
    engine: IcpEngine | None = None,
    progress: Callable[[int], None] | None = None,
) -> ShardReport:
    """Run one shard and write its rows (one file per table, atomically).

    Frames already in the covariances or failures table for this config hash and engine are
    skipped, so a killed job re-run finishes without duplicates or gaps.
    """
    t0 = time.perf_counter()
    engine = engine or make_engine(cfg)
    cfg_hash = cfg.result_hash()
    finished = set()
    for name in ("covariances", "failures"):
        finished |= tables.done_frames(table_roots[name], shard.sequence, cfg_hash, engine.name)
    todo = [(f, s) for f, s in zip(shard.frames, shard.splits, strict=True) if f not in finished]
    available = [f for f in reader.frames if reader.has_scan(f)]
    cache = _ScanCache(reader)
    rows: dict[str, list[dict]] = {name: [] for name in TABLES}
    for frame, split in todo:
        try:
            row, trials = process_frame(frame, cache, available, cfg, engine)
            row["split"] = split
            rows["covariances"].append(row)
            rows["trials"].extend(trials)
        except Exception as exc:
            stage = getattr(exc, "neucov_stage", "unknown")
            log.error(
                "sequence %s frame %d failed at %s: %s\n%s",
                shard.sequence,
                frame,
                stage,
                exc,
                traceback.format_exc(limit=3),
            )
            rows["failures"].append(_failure_row(frame, stage, exc, cfg_hash, engine.name))
        if progress:
            progress(1)
    stem = f"shard-{shard.shard_id}-{cfg_hash}-{engine.name}"
    files = []
    # Failures and trials first: a frame counts as done once its covariance row exists, so a kill
    # between two writes leaves at worst trials that the re-run overwrites under the same name.
    for name in ("trials", "failures", "covariances"):
        if rows[name]:
            path = tables.write_partition_file(
                table_roots[name],
                shard.sequence,
                stem,
                tables.to_table(name, rows[name]),
                {
                    "config": cfg.model_dump(mode="json"),
                    "config_hash": cfg_hash,
                    "engine": engine.name,
                },
            )
            files.append(str(path))
    return ShardReport(
        sequence=shard.sequence,
        shard_id=shard.shard_id,
        done=len(rows["covariances"]),
        failed=len(rows["failures"]),
        skipped=len(shard.frames) - len(todo),
        trials=len(rows["covariances"]) * cfg.perturbation.n_trials,
        seconds=time.perf_counter() - t0,
        files=tuple(files),
        failures=tuple(f"{r['frame']}: {r['message']}" for r in rows["failures"]),
    )
