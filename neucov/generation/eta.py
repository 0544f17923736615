"""How long a generation run will take, before it runs: the plan's ETA.

Where the tables already hold rows of the run's configuration, the plan times the rest from
them (`job.dry_run`). On a fresh data root there are none, so this module times one real scan
first: it builds the scan's local map(s) and runs a few of its trials with the configured engine
and settings, exactly as `process_frame` does, then scales

    seconds per trial = (trial time at n2 trials - trial time at n1) / (n2 - n1)
    seconds per scan = frame time at n2 trials + (n_trials - n2) * seconds per trial
    ETA = scans to do * seconds per scan / scans in parallel

(two probes of the same scan, with one trial per map draw and with a few more, tell what a scan
costs once, its maps, the engine's search structure per map and the closed forms, from what
each trial costs). The scans are timed as many at once as the run processes in parallel.

Where no scan can be read (no data yet), the ETA is a labelled range from the per-trial times
measured on paper-size KITTI scans (BENCHMARKS.md), not a single number.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from neucov.config import NeucovConfig
from neucov.datasets.reader import SequenceReader
from neucov.errors import NeucovError
from neucov.generation import job
from neucov.generation.localmap import ProblemBuilder

log = logging.getLogger(__name__)

#: Trials the probe runs (at least one per map draw, and at least 2 for a covariance).
PROBE_TRIALS = 16
#: Seconds per trial per core, (low, high), for the range given when no scan can be timed:
#: Open3D took 0.2-0.37 s per trial on real KITTI scans at the paper's voxels (DESIGN.md).
TRIAL_S_RANGE = {"open3d": (0.05, 0.4), "fast": (0.005, 0.05)}
#: Seconds per local map, (low, high), for the same range.
MAP_S_RANGE = (0.05, 5.0)


@dataclass(frozen=True)
class ScanTiming:
    """One reference scan, timed at two trial counts.

    fixed_s : seconds a scan costs whatever its trials (loading, local map(s), the engine's
        search structure per map, closed forms, the row); trial_s : seconds per trial;
    n_probe : trials of the larger probe.
    """

    sequence: str
    frame: int
    fixed_s: float
    trial_s: float
    n_probe: int
    engine: str

    def seconds_per_scan(self, n_trials: int) -> float:
        """Seconds for the scan with ``n_trials`` trials."""
        return self.fixed_s + self.trial_s * n_trials


def _process(reader, frame: int, cfg: NeucovConfig, n: int, engine) -> tuple[float, float]:
    """(frame seconds, trial seconds) of `process_frame` with `n` trials, writing nothing."""
    probe_cfg = cfg.model_copy(
        update={"perturbation": cfg.perturbation.model_copy(update={"n_trials": n})}
    )
    builder = ProblemBuilder(reader, cfg.local_map, cfg.seed)
    t0 = time.perf_counter()
    with job.one_blas_thread():
        row, _ = job.process_frame(frame, builder, probe_cfg, engine)
    return time.perf_counter() - t0, row["seconds"]


def time_one_scan(
    reader: SequenceReader, frame: int, cfg: NeucovConfig, n_probe: int = PROBE_TRIALS
) -> ScanTiming:
    """Process ``frame`` of ``reader`` as generation does, twice: with one trial per map draw
    (at least 2) and with min(n_trials, that + n_probe) trials (at least one more); writes
    nothing. Raises what processing the frame raises."""
    n = cfg.perturbation.n_trials
    n1 = max(cfg.local_map.map_draws, 2)
    n2 = max(min(n, n1 + n_probe), n1 + 1)
    engine = job.make_engine(cfg.icp, cfg.generation.icp_threads)
    _, trials1 = _process(reader, frame, cfg, n1, engine)
    total2, trials2 = _process(reader, frame, cfg, n2, engine)
    trial_s = max(trials2 - trials1, 0.0) / (n2 - n1)
    return ScanTiming(
        reader.sequence, frame, max(total2 - n2 * trial_s, 0.0), trial_s, n2, engine.name
    )


def parallel_scans(cfg: NeucovConfig, cpus: int | None = None) -> int:
    """Scans processed at once: the runner's workers, bounded by this machine's cores for the
    runners that run here (a Dask or Ray cluster at an address has cores of its own)."""
    gen = cfg.generation
    if gen.task_runner == "sequential":
        return 1
    remote = (gen.task_runner == "dask" and gen.dask_address) or (
        gen.task_runner == "ray" and gen.ray_address
    )
    if remote:
        return gen.max_workers
    cpus = cpus or os.cpu_count() or 1
    return max(1, min(gen.max_workers, cpus // max(gen.icp_threads, 1)))


@dataclass(frozen=True)
class Plan(job.DryRun):
    """A dry run whose ETA is timed on one scan, or a range where no scan could be timed."""

    eta_range_s: tuple[float, float] | None = None

    def markdown(self) -> str:
        text = super().markdown()
        if self.eta_range_s is None:
            return text
        lo, hi = self.eta_range_s
        head = text.rsplit("\n", 1)[0]
        return (
            f"{head}\nto do: {self.todo} scans, {self.parallel} in parallel: between "
            f"{_duration(lo)} and {_duration(hi)} ({self.rate_source})"
        )


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _time_together(
    readers: Mapping[str, SequenceReader], frames: Sequence[tuple[str, int]], cfg: NeucovConfig
) -> list[ScanTiming]:
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=len(frames)) as pool:
        futures = [pool.submit(time_one_scan, readers[s], f, cfg) for s, f in frames]
        return [fut.result() for fut in futures]


def _todo_frames(plan: job.DryRun, cfg: NeucovConfig, roots) -> list[tuple[str, int]]:
    out = []
    engine = job.engine_name(cfg.icp)
    for seq in sorted({s.sequence for s in plan.shards}):
        status = job.frame_status(roots, seq, cfg.result_hash(), engine)
        frames = [f for s in plan.shards if s.sequence == seq for f in s.frames]
        out += [(seq, f) for f in frames if f not in status.done and f not in status.failed]
    return out


def dry_run(
    readers: Mapping[str, SequenceReader],
    shards: Sequence[job.Shard],
    cfg: NeucovConfig,
    table_roots: Mapping[str, str | Path],
    retry_failed: bool = False,
    rebuild_stale: bool = True,
) -> job.DryRun:
    """`job.dry_run` (stale rows counted), with the ETA timed on one scan of the plan when the
    tables hold no row of this configuration (a fresh data root), or a labelled range when no
    scan can be read."""
    plan = job.dry_run(shards, cfg, table_roots, retry_failed, readers, rebuild_stale)
    if plan.todo == 0 or "this configuration" in plan.rate_source:  # measured on its own rows
        return plan
    parallel = parallel_scans(cfg)
    todo = _todo_frames(plan, cfg, table_roots) or [
        (s.sequence, f) for s in plan.shards for f in s.frames
    ]
    # As many frames as run at once, timed together (the cores and the interpreter are shared
    # the way the run shares them), spread over the run away from the sequences' ends.
    probes = [todo[(i + 1) * len(todo) // (parallel + 1)] for i in range(parallel)]
    n = cfg.perturbation.n_trials
    try:
        timings = _time_together(readers, probes, cfg)
    except (NeucovError, KeyError) as exc:
        log.info("no scan to time for the ETA (%s): giving a range", exc)
        low, high = TRIAL_S_RANGE[job.engine_name(cfg.icp)]
        maps = cfg.local_map.map_draws
        per_lo, per_hi = n * low + maps * MAP_S_RANGE[0], n * high + maps * MAP_S_RANGE[1]
        scale = plan.todo / parallel
        return Plan(
            **{f.name: getattr(plan, f.name) for f in dataclasses.fields(job.DryRun)}
            | {
                "seconds_per_scan": (per_lo + per_hi) / 2,
                "parallel": parallel,
                "rate_source": f"no scan could be read to time: {low}-{high} s per trial and "
                f"{MAP_S_RANGE[0]}-{MAP_S_RANGE[1]} s per map ({maps} per scan) with "
                f"{job.engine_name(cfg.icp)}",
            },
            eta_range_s=(per_lo * scale, per_hi * scale),
        )
    per_scan = sum(t.seconds_per_scan(n) for t in timings) / len(timings)
    where = ", ".join(f"{t.sequence}:{t.frame}" for t in timings)
    fixed = sum(t.fixed_s for t in timings) / len(timings)
    trial = sum(t.trial_s for t in timings) / len(timings)
    source = (
        f"timed on {len(timings)} scan(s) of this run at once ({where}) with {timings[0].engine}: "
        f"{fixed:.2f} s a scan (maps, closed forms) + {trial:.3f} s a trial x {n} trials"
    )
    return dataclasses.replace(
        plan, seconds_per_scan=per_scan, rate_source=source, parallel=parallel
    )
