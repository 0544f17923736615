"""The per-scan path outside the ICP trials (local map, normals, closed forms), side by side with
BLAS threads at their default and at one (neucov.generation.job.one_blas_thread), on real
KITTI frames.

Each frame runs both ways back to back, alternating which goes first; covariances and closed
forms must be bit-identical. Prints the non-ICP seconds per frame and their medians.

    python benchmarks/bench_frame_path.py --kitti-root ../shared/kitti --frames 22 23 24 25 26 27 28
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

import numpy as np

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.generation import ProblemBuilder
from neucov.generation import job as generate
from neucov.icp.factory import make_engine


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti-root", type=Path, default=Path("../shared/kitti"))
    ap.add_argument("--frames", type=int, nargs="+", default=[22, 23, 24, 25, 26, 27, 28])
    ap.add_argument("--n-trials", type=int, default=20)
    ap.add_argument("--output", type=Path, default=None)
    args = ap.parse_args()
    cfg = build_config(
        {
            "local_map": {"n_prev": 20, "n_next": 10, "map_voxel_m": 1.0, "scan_voxel_m": 0.1},
            "perturbation": {"n_trials": args.n_trials},
            "icp": {"engine": "fast"},
            "generation": {"icp_threads": 2},
        }
    )
    reader = KittiOdometryReader(args.kitti_root, "00")
    builder = ProblemBuilder(reader, cfg.local_map, cfg.seed)
    engine = make_engine(cfg.icp, cfg.generation.icp_threads)
    generate.process_frame(args.frames[0], builder, cfg, engine)  # reads, compiles
    out = []
    for i, frame in enumerate(args.frames):
        res = {}
        order = ["default", "one"] if i % 2 == 0 else ["one", "default"]
        for how in order:
            ctx = generate.one_blas_thread() if how == "one" else contextlib.nullcontext()
            with ctx:
                t = time.perf_counter()
                row, _ = generate.process_frame(frame, builder, cfg, engine)
                res[how] = (time.perf_counter() - t - row["seconds"], row)
        same = all(
            np.array_equal(res["default"][1][c], res["one"][1][c])
            for c in ("cov", "cov_hessian", "cov_censi")
        )
        out.append(
            {"frame": frame, "default_s": res["default"][0], "one_thread_s": res["one"][0],
             "identical": same}
        )  # fmt: skip
        print(out[-1], flush=True)
    med = {k: float(np.median([r[k] for r in out])) for k in ("default_s", "one_thread_s")}
    print("median non-ICP seconds per frame:", med)
    if args.output:
        args.output.write_text(json.dumps({"frames": out, "median": med}, indent=1) + "\n")


if __name__ == "__main__":
    main()
