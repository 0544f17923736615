"""GPU check of the fast ICP engine, ready to run on a machine with a CUDA GPU (< 5 minutes).

On one real KITTI scan (``--kitti-root``, frame 25 by default) or, without KITTI, a simulated
HDL-64E scan of the built-in world at the same density: n = 1000 trials at the paper's settings
on the torch path (``--device``, default cuda) and on the native C++/OpenMP path, side by side;
agreement of both with Open3D from the same starts on a subset (within 1 cm and 0.05 deg); trials
per second and the peak GPU memory. Prints one JSON object; ``--output`` writes it too.

    python benchmarks/gpu_check.py --kitti-root ../shared/kitti --output gpu_check.json
    python benchmarks/gpu_check.py --device cpu --n-trials 50 --n-reference 10   # a dry run
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from neucov.icp.engine import IcpConfig, IcpProblem
from neucov.icp.fast_engine import FastEngine
from neucov.lie import se3_exp, se3_log

SIGMA = np.r_[1.0, 1.0, 1.0, np.deg2rad([5.0, 5.0, 5.0])]


def simulated_problem(seed: int = 0) -> tuple[IcpProblem, str]:
    """Scan 25 of a simulated street drive against its 20 + 10 local map (the library's code)."""
    import tempfile

    from neucov.datasets import KittiOdometryReader
    from neucov.sim import SimConfig, simulate_sequence

    root = Path(tempfile.mkdtemp(prefix="neucov-gpu-check-"))
    simulate_sequence(root, "00", SimConfig(n_scans=36, seed=seed))
    return _problem(KittiOdometryReader(root, "00"), 25), f"simulated drive (seed {seed}), frame 25"


def _problem(reader, k: int) -> IcpProblem:
    from neucov.generation.localmap import (
        LocalMapConfig,
        build_local_map,
        local_map_frames,
        voxel_down_sample,
    )

    available = [f for f in reader.frames if reader.has_scan(f)]
    frames = local_map_frames(k, available, 20, 10, "skip")
    if frames is None:
        raise SystemExit(f"frame {k} has no full 20 + 10 local map in {reader.root}")
    scans = {j: reader.scan(j).points_velo for j in frames}
    poses = {j: reader.pose(j) for j in [k, *frames]}
    local = build_local_map(k, scans, poses, frames, LocalMapConfig())
    scan = voxel_down_sample(reader.scan(k).points_velo, 0.1)
    return IcpProblem(scan, local.points, local.normals)


def agreement(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Fraction of trials whose results are within 1 cm and 0.05 deg of each other."""
    d = se3_log(np.linalg.inv(T_a) @ T_b)
    ok = (np.linalg.norm(d[:, :3], axis=1) < 0.01) & (
        np.linalg.norm(d[:, 3:], axis=1) < np.deg2rad(0.05)
    )
    return float(ok.mean())


def timed(engine: FastEngine, problem: IcpProblem, T0: np.ndarray) -> tuple[np.ndarray, float]:
    engine.register(problem, T0[:2])  # grid build, kernel compilation, CUDA context
    if engine.backend.startswith("cuda"):
        torch.cuda.synchronize()
    t = time.perf_counter()
    out = engine.register(problem, T0).T_map_scan
    if engine.backend.startswith("cuda"):
        torch.cuda.synchronize()
    return out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kitti-root", type=Path, default=None)
    ap.add_argument("--frame", type=int, default=25)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--n-trials", type=int, default=1000)
    ap.add_argument("--n-reference", type=int, default=100, help="trials checked against Open3D")
    ap.add_argument("--output", type=Path, default=None)
    args = ap.parse_args()

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("no CUDA device: run with --device cpu for a dry run of the script")
    if args.kitti_root and (args.kitti_root / "sequences" / "00").is_dir():
        from neucov.datasets import KittiOdometryReader

        problem = _problem(KittiOdometryReader(args.kitti_root, "00"), args.frame)
        source = f"KITTI 00 frame {args.frame}"
    else:
        problem, source = simulated_problem()
    params = IcpConfig(max_correspondence_m=1.0, max_iterations=30)
    T0 = se3_exp(np.random.default_rng(0).normal(size=(args.n_trials, 6)) * SIGMA)

    gpu = FastEngine(params, device=args.device)
    if gpu.backend.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    T_gpu, s_gpu = timed(gpu, problem, T0)
    peak = torch.cuda.max_memory_allocated() if gpu.backend.startswith("cuda") else 0
    native = FastEngine(params, device="native", n_threads=os.cpu_count())
    T_nat, s_nat = timed(native, problem, T0)

    from neucov.icp.open3d_engine import Open3dEngine

    k = min(args.n_reference, args.n_trials)
    t = time.perf_counter()
    T_ref = Open3dEngine(params, count_iterations=False).register(problem, T0[:k]).T_map_scan
    s_ref = time.perf_counter() - t
    report = {
        "problem": source,
        "scan_points": len(problem.scan_points),
        "map_points": len(problem.map_points),
        "n_trials": args.n_trials,
        "torch_device": gpu.backend,
        "gpu_name": torch.cuda.get_device_name() if gpu.backend.startswith("cuda") else None,
        "torch_trials_per_s": args.n_trials / s_gpu,
        "torch_peak_gpu_memory_mib": peak / 2**20,
        "native_threads": native.n_threads,
        "native_trials_per_s": args.n_trials / s_nat,
        "open3d_trials_per_s_one_process": k / s_ref,
        "n_checked_against_open3d": k,
        "agreement_torch_vs_open3d": agreement(T_gpu[:k], T_ref),
        "agreement_native_vs_open3d": agreement(T_nat[:k], T_ref),
        "agreement_torch_vs_native_all": agreement(T_gpu, T_nat),
    }
    text = json.dumps(report, indent=1)
    print(text)
    if args.output:
        args.output.write_text(text + "\n")


if __name__ == "__main__":
    main()
