"""Variants of the native ICP kernel side by side on real KITTI frames, from the same starts.

Each variant is a copy of neucov/icp/_native/fast_icp.cpp (same C ABI: kernels older than the
coarse phase's `coarse_stride` argument, 2026-12-18, no longer fit), compiled here with the
package's own flags (plus any -D given after a colon), then run on the same problems (the
paper-size local maps of bench_icp_engines.kitti_problem) and the same starts, the variants
alternating within each frame and repetition, so that drifts of the machine fall on all of them
alike. The first variant is the reference: every other one is checked bit for bit against it
(poses and iteration counts, `numpy.array_equal`) and reported "bit-equal" or "DIFFERENT".

    git show HEAD~1:neucov/icp/_native/fast_icp.cpp > /tmp/previous.cpp
    python benchmarks/bench_kernel_variants.py previous=/tmp/previous.cpp \\
        current=neucov/icp/_native/fast_icp.cpp --frames 20 23 25 28 30 --n-trials 100 --reps 2
    # a compile-time constant swept:  fast=variant.cpp:-DMY_CONSTANT=0.3

Trials per second exclude the grid build (a warm-up call of two trials builds it), on all cores
unless --threads says otherwise.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_icp_engines as icp_bench  # noqa: E402

from neucov.icp._native import build  # noqa: E402
from neucov.icp.engine import IcpConfig  # noqa: E402
from neucov.icp.fast_engine import FastEngine  # noqa: E402


def compile_variant(spec: str, out_dir: Path) -> tuple[str, ctypes.CDLL]:
    """NAME=PATH[:-DFLAG ...] compiled with the package's flags; returns (name, library)."""
    name, _, rest = spec.partition("=")
    path, _, defines = rest.partition(":")
    compiler = shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        raise SystemExit("no C++ compiler on PATH")
    lib_path = out_dir / f"{name}.so"
    try:
        build.compile_kernel(compiler, Path(path), lib_path, defines.split())
    except build.NativeBuildError as exc:
        raise SystemExit(str(exc)) from exc
    lib = ctypes.CDLL(str(lib_path))
    build._declare(lib)
    return name, lib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "variants", nargs="+", help="NAME=PATH[:-DFLAG ...]; the first is the reference"
    )
    ap.add_argument("--frames", type=int, nargs="+", default=[20, 23, 25, 28, 30])
    ap.add_argument("--n-trials", type=int, default=100)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--regime", choices=sorted(icp_bench.REGIME_SIGMA), default="paper")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument(
        "--kitti-root", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "kitti"
    )
    ap.add_argument("--output", type=Path)
    args = ap.parse_args()

    params = IcpConfig(max_correspondence_m=1.0, max_iterations=30)
    sigma = icp_bench.REGIME_SIGMA[args.regime]
    with tempfile.TemporaryDirectory() as tmp:
        libs = dict(compile_variant(spec, Path(tmp)) for spec in args.variants)
        names = list(libs)
        rates: dict[str, dict[int, list[float]]] = {v: {} for v in names}
        differ: dict[str, list[int]] = {v: [] for v in names}
        for frame in args.frames:
            problem = icp_bench.kitti_problem(args.kitti_root, frame)
            T0 = icp_bench.initial_poses(args.n_trials, frame, sigma)
            for rep in range(args.reps):
                reference = None
                for name in names:
                    build.load = lambda lib=libs[name]: lib  # what FastEngine loads
                    engine = FastEngine(params, device="native", n_threads=args.threads)
                    engine.register(problem, T0[:2])  # grid build and warm-up
                    t = time.perf_counter()
                    result = engine.register(problem, T0)
                    rate = args.n_trials / (time.perf_counter() - t)
                    rates[name].setdefault(frame, []).append(rate)
                    if reference is None:
                        reference, same = result, True
                    else:
                        same = np.array_equal(
                            result.T_map_scan, reference.T_map_scan
                        ) and np.array_equal(result.iterations, reference.iterations)
                    if not same and frame not in differ[name]:
                        differ[name].append(frame)
                    reuse = engine.last_stats["reuse_fraction"]
                    print(
                        f"frame {frame} rep {rep} {name:>12}: {rate:7.2f} trials/s, reuse "
                        f"{reuse:.3f}, {'bit-equal' if same else 'DIFFERENT'}",
                        flush=True,
                    )
    print("\nmean trials/s over repetitions")
    print("| variant | " + " | ".join(str(f) for f in args.frames) + " | mean | bit-equal |")
    print("|---" * (len(args.frames) + 3) + "|")
    for name in names:
        per = [float(np.mean(rates[name][f])) for f in args.frames]
        cells = " | ".join(f"{r:.1f}" for r in per)
        equal = f"no, frames {differ[name]}" if differ[name] else "yes"
        print(f"| {name} | {cells} | {np.mean(per):.2f} | {equal} |")
    if args.output:
        args.output.write_text(json.dumps({
            "variants": args.variants, "regime": args.regime, "n_trials": args.n_trials,
            "frames": args.frames, "trials_per_s": rates, "different_frames": differ,
        }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
