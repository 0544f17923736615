"""What one more map draw of a scan costs, stage by stage, and whether holding the window's scans
as Open3D clouds (converted once, copied and moved per draw) builds a draw faster than the
direct build (neucov.generation.localmap.build_local_map: numpy transform into one array, one
conversion to Open3D).

For every frame, draws 1..R of its prior map (mapping poses noised as in the demo profile); per
draw, back to back: the direct build (its stages timed apart: merge in scan k's frame, conversion
to Open3D, 1 m voxels, normals), the cached-cloud build, and the fast engine's setup on that map
(its nearest-neighbour grid, at the engine's cell size and at 1 m) and its trials. One BLAS
thread and one Open3D thread, as a generation worker runs. Simulated frames come from a drive
with the demo profile's simulator settings; KITTI frames from the sample if present.

    python benchmarks/bench_map_draws.py --kitti-root ../shared/kitti \
        --output benchmarks/results/map_draws_<date>.json
"""

# ruff: noqa: B023  (every closure below is timed at once, inside the iteration that made it)
from __future__ import annotations

import argparse
import datetime as dt
import json
import platform
import time
from pathlib import Path

import numpy as np

from neucov.evaluation.report_header import commit_label

REPO = Path(__file__).resolve().parents[1]


def _machine() -> str:
    model = ""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    import os

    return f"{model or platform.processor()}, {os.cpu_count()} CPUs, {platform.system()}"


def _timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def frame_draws(reader, frame: int, settings, n_draws: int, engine_cls, icp, n_trials: int):
    """Per-draw seconds of each stage for draws 1..n_draws of one frame."""
    import open3d as o3d

    from neucov.generation import ProblemBuilder
    from neucov.generation.localmap import build_local_map
    from neucov.generation.perturb import initial_poses
    from neucov.icp.engine import IcpProblem
    from neucov.icp.nn_grid import build_grid
    from neucov.lie import se3_inv

    builder = ProblemBuilder(reader, settings, seed=0)
    scan = builder.build(frame, 0).problem.scan_points
    frames = list(builder.build(frame, 0).local_map.frames_used)
    scans = {f: builder.scan(f) for f in frames}
    t_convert, clouds = _timed(
        lambda: {
            f: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)) for f, p in scans.items()
        }
    )
    rng = np.random.default_rng(frame)
    xi = rng.normal(0.0, [0.018, 0.013, 0.009, 5e-4, 3e-4, 5e-4], (n_trials, 6))
    rows = []
    for draw in range(1, n_draws + 1):
        poses = {f: builder.map_pose(f, draw) for f in frames}
        poses[frame] = reader.pose(frame)
        T_k = se3_inv(np.asarray(reader.pose(frame)))
        row = {"draw": draw}
        row["direct_s"], lmap = _timed(
            lambda: build_local_map(frame, scans, poses, frames, settings)
        )

        def merge():
            out = np.empty((sum(len(p) for p in scans.values()), 3))
            at = 0
            for f in frames:
                T = T_k @ poses[f]
                part = out[at : at + len(scans[f])]
                np.matmul(scans[f], T[:3, :3].T, out=part)
                part += T[:3, 3]
                at += len(scans[f])
            return out

        row["merge_s"], merged = _timed(merge)
        row["to_open3d_s"], cloud = _timed(
            lambda: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(merged))
        )
        row["voxel_s"], reduced = _timed(lambda: cloud.voxel_down_sample(settings.map_voxel_m))

        def normals():
            reduced.estimate_normals(
                o3d.geometry.KDTreeSearchParamHybrid(
                    settings.normal_radius_m, settings.normal_max_nn
                )
            )
            reduced.orient_normals_towards_camera_location(np.zeros(3))

        row["normals_s"], _ = _timed(normals)

        def cached():
            m = o3d.geometry.PointCloud()
            for f in frames:
                moved = o3d.geometry.PointCloud(clouds[f])
                moved.transform(T_k @ poses[f])
                m += moved
            r = m.voxel_down_sample(settings.map_voxel_m)
            r.estimate_normals(
                o3d.geometry.KDTreeSearchParamHybrid(
                    settings.normal_radius_m, settings.normal_max_nn
                )
            )
            r.orient_normals_towards_camera_location(np.zeros(3))
            return r

        row["cached_clouds_s"], _ = _timed(cached)
        P, N = lmap.points, lmap.normals
        row["grid_s"], _ = _timed(lambda: build_grid(P, N, icp.max_correspondence_m))
        row["grid_1m_s"], _ = _timed(lambda: build_grid(P, N, icp.max_correspondence_m, cell_m=1.0))
        engine = engine_cls(icp, n_threads=1)
        problem = IcpProblem(scan, P, N)
        row["engine_total_s"], _ = _timed(
            lambda: engine.register(problem, initial_poses(xi, np.eye(4)))
        )
        coarse = engine_cls(icp, n_threads=1, cell_m=1.0)
        row["engine_total_1m_s"], _ = _timed(
            lambda: coarse.register(problem, initial_poses(xi, np.eye(4)))
        )
        row["n_map_points"] = len(P)
        rows.append(row)
    return {
        "frame": frame,
        "n_merged_points": int(sum(len(p) for p in scans.values())),
        "n_scan_points": len(scan),
        "convert_window_once_s": t_convert,
        "draws": rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "kitti")
    ap.add_argument("--sim-frames", type=int, nargs="+", default=[12, 18, 24, 30])
    ap.add_argument("--kitti-frames", type=int, nargs="+", default=[20, 23, 26, 29])
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--n-trials", type=int, default=2, help="trials per draw")
    ap.add_argument("--work", type=Path, default=Path("/tmp/neucov_bench_map_draws"))
    ap.add_argument("--output", type=Path, default=None)
    args = ap.parse_args()

    import open3d as o3d
    import yaml
    from threadpoolctl import threadpool_limits

    from neucov.config import build_config
    from neucov.datasets import KittiOdometryReader
    from neucov.icp.fast_engine import FastEngine
    from neucov.sim import simulate_sequence

    demo = yaml.safe_load((REPO / "data_catalog.yaml").read_text())["profiles"]["demo"]
    cfg = build_config({k: demo[k] for k in ("sim", "local_map", "perturbation", "icp")})
    o3d.utility.set_max_threads(1)
    sources = []
    if not (args.work / "sequences" / "p00" / "sim_info.json").is_file():
        simulate_sequence(args.work, "p00", cfg.sim)
    sources.append(("sim p00", KittiOdometryReader(args.work, "p00"), args.sim_frames))
    if (args.kitti_root / "sequences" / "00").is_dir():
        sources.append(("kitti 00", KittiOdometryReader(args.kitti_root, "00"), args.kitti_frames))
    results = []
    with threadpool_limits(1, "blas"):
        for name, reader, frames in sources:
            for frame in frames:
                r = frame_draws(
                    reader, frame, cfg.local_map, args.draws, FastEngine, cfg.icp, args.n_trials
                )
                r["source"] = name
                results.append(r)
                med = {k: np.median([d[k] for d in r["draws"]]) for k in r["draws"][0]}
                print(
                    f"{name} frame {frame}: {r['n_merged_points']} merged -> "
                    f"{med['n_map_points']:.0f} map points; per draw (median of {args.draws}) "
                    f"direct {med['direct_s'] * 1e3:.0f} ms = merge {med['merge_s'] * 1e3:.0f} + "
                    f"to Open3D {med['to_open3d_s'] * 1e3:.0f} + voxel {med['voxel_s'] * 1e3:.0f}"
                    f" + normals {med['normals_s'] * 1e3:.0f}; cached clouds "
                    f"{med['cached_clouds_s'] * 1e3:.0f} ms; engine "
                    f"{med['engine_total_s'] * 1e3:.0f} ms (grid {med['grid_s'] * 1e3:.0f}, "
                    f"at 1 m {med['grid_1m_s'] * 1e3:.0f})"
                )
    summary = {}
    for name, _, _ in sources:
        rows = [d for r in results if r["source"] == name for d in r["draws"]]
        summary[name] = {
            k: float(np.median([d[k] for d in rows])) for k in rows[0] if k.endswith("_s")
        }
    commit = commit_label()
    out = {
        "benchmark": "map_draws",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "commit": commit,
        "machine": _machine(),
        "config": {
            "local_map": cfg.local_map.model_dump(mode="json"),
            "icp": cfg.icp.model_dump(mode="json"),
            "sim": cfg.sim.model_dump(mode="json"),
            "draws_per_frame": args.draws,
            "trials_per_draw": args.n_trials,
            "threads": "1 BLAS, 1 Open3D, 1 engine",
        },
        "median_per_draw_s": summary,
        "frames": results,
    }
    print(json.dumps(summary, indent=1))
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(out, indent=1) + "\n")
        print("wrote", args.output)


if __name__ == "__main__":
    main()
