"""Side-by-side benchmark of the ICP engines on real KITTI scans and local maps.

For each reference frame: the local map (scans k-20..k+10 without k, moved with the ground truth
into scan k's frame, 1 m voxels, Open3D normals with hybrid radius 3 m / 30 neighbours), the scan
at 0.1 m, n initial poses T = exp(xi), xi ~ N(0, diag(1 m, 1 m, 1 m, 5 deg, 5 deg, 5 deg)), or with
``--regime deployment`` the deployment regime's centimetre starts (REGIME_SIGMA).

- reference: Open3dEngine at its fastest setting here, one Open3D thread per process and one
  process per core; run twice, from two seeds, for the covariance noise floor;
- fast: FastEngine on all cores, from the first seed's poses.
Prints trials/s for each and their ratio, the trial-by-trial agreement (within 1 cm and 0.05 deg
of Open3D from identical starts), KL(fast || ref a) against KL(ref b || ref a), and a profile of
the fast engine (grid build, search versus reuse, time per point visit).

    python benchmarks/bench_icp_engines.py --frames 25 28 --n-trials 40 --output bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from neucov.icp.engine import IcpConfig, IcpProblem
from neucov.icp.fast_engine import FastEngine
from neucov.lie import se3_exp, se3_log

#: Start sigmas (m, m, m, rad, rad, rad) per regime: the paper's 1 m / 5 deg, and the deployment
#: regime's on this sample (the filter's one-step prediction error that
#: scripts/kitti_deployment.py measures on KITTI 00 frames 0-40).
REGIME_SIGMA = {
    "paper": np.r_[1.0, 1.0, 1.0, np.deg2rad([5.0, 5.0, 5.0])],
    "deployment": np.r_[0.0587, 0.0241, 0.0174, np.deg2rad([0.087, 0.098, 0.100])],
}
SIGMA = REGIME_SIGMA["paper"]


def kitti_problem(root: Path, k: int) -> IcpProblem:
    """Scan k at 0.1 m against its paper-size local map, built by the library's own code."""
    from neucov.datasets import KittiOdometryReader
    from neucov.generation.localmap import (
        LocalMapConfig,
        build_local_map,
        local_map_frames,
        voxel_down_sample,
    )

    reader = KittiOdometryReader(root, "00")
    available = [f for f in reader.frames if reader.has_scan(f)]
    frames = local_map_frames(k, available, 20, 10, "skip")
    scans = {j: reader.scan(j).points_velo for j in frames}
    poses = {j: reader.pose(j) for j in [k, *frames]}
    local = build_local_map(k, scans, poses, frames, LocalMapConfig())
    scan = voxel_down_sample(reader.scan(k).points_velo, 0.1)
    return IcpProblem(scan, local.points, local.normals)


def initial_poses(n: int, seed: int, sigma: np.ndarray = SIGMA) -> np.ndarray:
    return se3_exp(np.random.default_rng(seed).normal(size=(n, 6)) * sigma)


def _reference_worker(args):
    problem, T0, params = args
    from neucov.icp.open3d_engine import Open3dEngine, set_single_thread

    set_single_thread()
    return Open3dEngine(params, count_iterations=False).register(problem, T0).T_map_scan


def run_reference(problem, T0, params, n_proc):
    chunks = [c for c in np.array_split(T0, n_proc) if len(c)]
    with ProcessPoolExecutor(n_proc) as pool:
        t = time.perf_counter()
        out = list(pool.map(_reference_worker, [(problem, c, params) for c in chunks]))
        return np.concatenate(out), time.perf_counter() - t


def covariance(T_hat: np.ndarray) -> np.ndarray:
    xi = se3_log(T_hat)  # T_gt is the identity in scan k's frame
    return xi.T @ xi / (len(xi) - 1)


def kl_or_nan(Y_p: np.ndarray, Y_q: np.ndarray) -> float:
    """Bare KL(N(0, Y_p) || N(0, Y_q)) (no resolution floor, the library's KL,
    neucov.learning.loss); NaN when a covariance is singular (n < 7 trials, say)."""
    import torch

    from neucov.errors import NeucovError
    from neucov.learning.loss import gaussian_kl

    try:
        kl = gaussian_kl(torch.as_tensor(Y_p), torch.as_tensor(Y_q), resolution_var=None)
    except NeucovError:
        return float("nan")
    return float(kl)


def agreement(Ta, Tb):
    D = np.linalg.inv(Ta) @ Tb
    ang = np.degrees(np.arccos(np.clip((np.trace(D[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return float(np.mean((np.linalg.norm(D[:, :3, 3], axis=1) < 0.01) & (ang < 0.05)))


def bench_frame(
    root: Path,
    k: int,
    n: int,
    n_proc: int,
    params: IcpConfig,
    sigma: np.ndarray = SIGMA,
    fast_params: IcpConfig | None = None,
) -> dict:
    """Open3D with `params` against the fast engine with `fast_params` (default the same)."""
    fast_params = fast_params or params
    t = time.perf_counter()
    problem = kitti_problem(root, k)
    t_problem = time.perf_counter() - t
    T0a, T0b = initial_poses(n, 1000 + k, sigma), initial_poses(n, 2000 + k, sigma)
    ref_a, s_ref = run_reference(problem, T0a, params, n_proc)
    ref_b, _ = run_reference(problem, T0b, params, n_proc)

    fast = FastEngine(fast_params, device="native", n_threads=n_proc)
    t = time.perf_counter()
    fast.grid(problem)
    s_grid = time.perf_counter() - t
    t = time.perf_counter()
    res = fast.register(problem, T0a)
    s_fast = time.perf_counter() - t
    stats = dict(fast.last_stats)
    no_reuse = FastEngine(fast_params, device="native", n_threads=n_proc, reuse=False)
    no_reuse.grid(problem)
    t = time.perf_counter()
    no_reuse.register(problem, T0a)
    s_no_reuse = time.perf_counter() - t

    Y_ref_a, Y_ref_b, Y_fast = covariance(ref_a), covariance(ref_b), covariance(res.T_map_scan)
    grid = fast.grid(problem)
    return {
        "frame": k,
        "scan_points": len(problem.scan_points),
        "map_points": len(problem.map_points),
        "n_trials": n,
        "coarse_stride": fast_params.coarse_stride,
        "problem_build_s": t_problem,
        "reference_trials_per_s": n / s_ref,
        "fast_trials_per_s": n / (s_grid + s_fast),
        "speedup": s_ref / (s_grid + s_fast),
        "agreement_1cm_0.05deg": agreement(ref_a, res.T_map_scan),
        "kl_fast_vs_ref": kl_or_nan(Y_fast, Y_ref_a),
        "kl_ref_b_vs_ref_a": kl_or_nan(Y_ref_b, Y_ref_a),
        "profile": {
            "grid_build_s": s_grid,
            "grid_entries": grid.n_candidates,
            "grid_cells": int(np.prod(grid.dims)),
            "icp_s": s_fast,
            "icp_s_without_reuse": s_no_reuse,
            "mean_iterations": float(res.iterations.mean()),
            "point_visits": stats["point_visits"],
            "searches": stats["searches"],
            "reuse_fraction": stats["reuse_fraction"],
            "coarse_restarts": stats["coarse_restarts"],
            "ns_per_point_visit_per_core": s_fast * n_proc / stats["point_visits"] * 1e9,
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[25, 28])
    ap.add_argument("--n-trials", type=int, default=1000)
    default_root = Path(__file__).resolve().parents[2] / "shared" / "kitti"
    ap.add_argument("--kitti-root", type=Path, default=default_root)
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--output", type=Path)
    ap.add_argument("--regime", choices=sorted(REGIME_SIGMA), default="paper")
    ap.add_argument(
        "--coarse-stride", type=int, default=0, help="the fast engine's icp.coarse_stride (0: off)"
    )
    args = ap.parse_args()
    params = IcpConfig()
    fast_params = IcpConfig(engine="fast", coarse_stride=args.coarse_stride)
    sigma = REGIME_SIGMA[args.regime]
    print(f"regime {args.regime}: start sigmas {np.round(sigma, 5).tolist()} (m, rad)")
    rows = []
    for k in args.frames:
        row = bench_frame(args.kitti_root, k, args.n_trials, args.cores, params, sigma, fast_params)
        rows.append(row)
        p = row["profile"]
        print(
            f"frame {k}: {row['scan_points']} scan / {row['map_points']} map points, "
            f"n={args.n_trials}\n"
            f"  reference {row['reference_trials_per_s']:.2f} trials/s ({args.cores} processes x 1 "
            f"thread), fast {row['fast_trials_per_s']:.2f} trials/s ({args.cores} threads): "
            f"x{row['speedup']:.1f}\n"
            f"  agreement {row['agreement_1cm_0.05deg']:.3f}; KL(fast||ref) "
            f"{row['kl_fast_vs_ref']:.3g} vs KL(ref b||ref a) {row['kl_ref_b_vs_ref_a']:.3g}\n"
            f"  profile: grid {p['grid_build_s']:.2f} s ({p['grid_entries']} entries), ICP "
            f"{p['icp_s']:.2f} s ({p['icp_s_without_reuse']:.2f} s without reuse), "
            f"{p['mean_iterations']:.1f} it/trial, reuse {p['reuse_fraction']:.2f}, "
            f"{p['coarse_restarts']} coarse restarts, "
            f"{p['ns_per_point_visit_per_core']:.0f} ns per point visit per core"
        )
    total = {
        "reference_trials_per_s": len(rows)
        * args.n_trials
        / sum(args.n_trials / r["reference_trials_per_s"] for r in rows),
        "fast_trials_per_s": len(rows)
        * args.n_trials
        / sum(args.n_trials / r["fast_trials_per_s"] for r in rows),
    }
    total["speedup"] = total["fast_trials_per_s"] / total["reference_trials_per_s"]
    print(f"overall: x{total['speedup']:.1f}")
    if args.output:
        out = {"regime": args.regime, "coarse_stride": args.coarse_stride, "frames": rows,
               "overall": total}  # fmt: skip
        args.output.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
