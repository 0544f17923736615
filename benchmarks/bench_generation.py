"""Scans per hour of covariance generation on real KITTI, side by side over execution settings.

Each setting runs the library's own per-scan path (neucov.generation.job.process_frame: local map,
reduced scan, n Monte Carlo trials, covariance, Hessian and Censi baselines) on the same frames,
in one run, so the numbers compare:

- open3d engine, P processes x 1 Open3D thread (frames spread over the processes);
- fast engine, 1 process x T threads (the trials of a scan spread over the threads);
- fast engine, P processes x 1 thread;
- any of the fast ones with the kernel's coarse phase (a fourth field, icp.coarse_stride).

    python benchmarks/bench_generation.py --kitti-root ../shared/kitti --frames 24 25 \
        --n-trials 1000 --output generation.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from bench_icp_engines import REGIME_SIGMA

from neucov.config import build_config
from neucov.generation import ProblemBuilder
from neucov.icp.factory import make_engine

#: The paper's local map and scan reduction; the start sigmas come from REGIME_SIGMA.
PAPER_LOCAL_MAP = {"n_prev": 20, "n_next": 10, "map_voxel_m": 1.0, "scan_voxel_m": 0.1}


def _cfg(engine: str, n_trials: int, threads: int, regime: str, coarse_stride: int = 0):
    sigma = REGIME_SIGMA[regime]
    return build_config(
        {
            "local_map": PAPER_LOCAL_MAP,
            "perturbation": {
                "regime": regime,
                "sigma_m": [float(v) for v in sigma[:3]],
                "sigma_deg": [float(v) for v in np.rad2deg(sigma[3:])],
                "n_trials": n_trials,
            },
            "icp": {"engine": engine, "coarse_stride": coarse_stride},
            "generation": {"icp_threads": threads},
        }
    )


def _worker(args) -> list[dict]:
    root, frames, engine, n_trials, threads, regime, coarse = args
    from neucov.datasets import KittiOdometryReader
    from neucov.generation import job as generate

    cfg = _cfg(engine, n_trials, threads, regime, coarse)
    reader = KittiOdometryReader(Path(root), "00")
    builder = ProblemBuilder(reader, cfg.local_map, cfg.seed)
    eng = make_engine(cfg.icp, cfg.generation.icp_threads)
    out = []
    for frame in frames:
        t0 = time.perf_counter()
        row, _ = generate.process_frame(frame, builder, cfg, eng)
        out.append(
            {
                "frame": frame,
                "wall_s": time.perf_counter() - t0,
                "icp_s": row["seconds"],
                "n_scan_points": row["n_scan_points"],
                "n_map_points": row["n_map_points"],
                "mean_iterations": row["mean_iterations"],
                "frac_off": row["frac_off"],
                # The worker process's peak resident memory so far (Linux: KiB).
                "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            }
        )
    return out


def run_setting(
    root: str,
    frames: list[int],
    engine: str,
    processes: int,
    threads: int,
    n_trials: int,
    regime: str = "paper",
    coarse: int = 0,
) -> dict:
    chunks = [frames[i::processes] for i in range(processes) if frames[i::processes]]
    t0 = time.perf_counter()
    # Every setting in fresh worker processes, so each peak RSS is that setting's own. spawn, not
    # fork: a child forked after the fast engine's OpenMP pool started deadlocks in libgomp.
    with ProcessPoolExecutor(len(chunks), mp_context=mp.get_context("spawn")) as pool:
        scans = [
            s
            for part in pool.map(
                _worker, [(root, c, engine, n_trials, threads, regime, coarse) for c in chunks]
            )
            for s in part
        ]
    wall = time.perf_counter() - t0
    return {
        "engine": engine,
        "processes": processes,
        "threads": threads,
        "n_trials": n_trials,
        "regime": regime,
        "coarse_stride": coarse,
        "scans": len(frames),
        "wall_s": wall,
        "scans_per_hour": 3600 * len(frames) / wall,
        "peak_rss_mib": max(s["peak_rss_mib"] for s in scans),
        "per_scan": scans,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--kitti-root", default=str(Path(__file__).resolve().parents[2] / "shared" / "kitti")
    )
    ap.add_argument("--frames", type=int, nargs="+", default=[24, 25])
    ap.add_argument("--n-trials", type=int, default=1000)
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 2)
    ap.add_argument(
        "--settings",
        nargs="+",
        default=["open3d:P:1", "fast:1:T", "fast:P:1"],
        help="engine:processes:threads[:coarse_stride], P/T = --cores",
    )
    ap.add_argument(
        "--regimes",
        nargs="+",
        choices=sorted(REGIME_SIGMA),
        default=["paper"],
        help="start distributions to time, each with every setting",
    )
    ap.add_argument("--output", type=Path)
    args = ap.parse_args()
    results = []
    for regime in args.regimes:
        for spec in args.settings:
            engine, p, t, *rest = spec.split(":")
            coarse = int(rest[0]) if rest else 0
            p = args.cores if p == "P" else int(p)
            t = args.cores if t == "T" else int(t)
            res = run_setting(
                args.kitti_root, args.frames, engine, p, t, args.n_trials, regime, coarse
            )
            results.append(res)
            print(
                f"{regime:10s} {engine:7s} {p} proc x {t} thr, coarse {coarse}: "
                f"{res['scans']} scans in "
                f"{res['wall_s']:.1f} s "
                f"-> {res['scans_per_hour']:.1f} scans/h at n={args.n_trials}, peak RSS "
                f"{res['peak_rss_mib']:.0f} MiB per process",
                flush=True,
            )
    report = {
        "machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d"),
        "frames": args.frames,
        "results": results,
    }
    if args.output:
        args.output.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
