"""Training throughput of the covariance models: samples per second and peak memory, for both
backbones at the small and the paper size, a few Adam steps each.

Scans come from the real KITTI sample when it is there (../shared/kitti, sequence 00), else
from the built-in simulator at the HDL-64E resolution; each is reduced as the model's profile
does (0.5 m voxels for small, 0.1 m for paper; PointNet++ resampled to its n_points). Every
configuration runs in its own process so its peak resident memory (ru_maxrss) is its own; on
CUDA the peak allocated GPU memory is reported too. The paper size is slow on a CPU: measure a
few steps only.

    python benchmarks/bench_training.py --steps 3 --batch-size 2 --threads 2 --output bench.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import time
from pathlib import Path

import numpy as np

KITTI = Path(__file__).resolve().parents[2] / "shared" / "kitti"
SETTINGS = {  # size -> (scan voxel [m], PointNet++ points)
    "small": (0.5, 2048),
    "paper": (0.1, 16384),
}


def load_scans(n: int) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    from neucov.datasets import KittiOdometryReader

    if (KITTI / "sequences" / "00" / "calib.txt").is_file():
        reader = KittiOdometryReader(KITTI, "00")
        source = "KITTI 00"
    else:
        import tempfile

        from neucov.sim import SimConfig, simulate_sequence

        root = Path(tempfile.mkdtemp())
        simulate_sequence(root, "00", SimConfig(n_scans=n, seed=0))
        reader = KittiOdometryReader(root, "00")
        source = "simulator (HDL-64E)"
    frames = [f for f in reader.frames if reader.has_scan(f)][:n]
    return [(s.points_velo, s.reflectance) for s in map(reader.scan, frames)], source


def run_one(backbone: str, size: str, steps: int, batch_size: int, threads: int, queue) -> None:
    import torch

    from neucov.config import ModelConfig
    from neucov.learning.data import ScanPreparer
    from neucov.learning.inference import choose_device
    from neucov.learning.loss import covariance_loss
    from neucov.learning.model import build_model

    torch.set_num_threads(threads)
    device = choose_device()
    voxel, n_points = SETTINGS[size]
    prep = ScanPreparer(voxel, n_points if backbone == "pointnet2" else None)
    raw, source = load_scans(batch_size)
    scans = [tuple(t.to(device) for t in prep(p, r)) for p, r in raw]
    torch.manual_seed(0)
    model = build_model(ModelConfig(backbone=backbone, size=size)).to(device)
    optimiser = torch.optim.Adam(model.parameters(), 1e-3)
    Y = torch.eye(6, dtype=torch.float64, device=device).expand(batch_size, 6, 6) * 1e-3
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    for _ in range(steps + 1):  # the first step warms up allocators and is not counted
        t0 = time.perf_counter()
        loss = covariance_loss(model(scans), Y).total
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    queue.put(
        {
            "backbone": backbone,
            "size": size,
            "device": str(device),
            "threads": threads,
            "scans": source,
            "points_per_scan": int(np.mean([len(p) for p, _ in scans])),
            "parameters": sum(p.numel() for p in model.parameters()),
            "batch_size": batch_size,
            "steps": steps,
            "seconds_per_step": float(np.median(times[1:])),
            "samples_per_s": batch_size / float(np.median(times[1:])),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rss_before_steps_mib": rss0 / 1024,
            "peak_cuda_mib": torch.cuda.max_memory_allocated() / 2**20
            if device.type == "cuda"
            else None,
        }
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--backbones", nargs="+", default=["cylinder3d", "pointnet2"])
    parser.add_argument("--sizes", nargs="+", default=["small", "paper"])
    parser.add_argument("--output", type=Path)
    args = parser.parse_args()
    ctx = mp.get_context("spawn")
    results = []
    for backbone in args.backbones:
        for size in args.sizes:
            queue = ctx.Queue()
            proc = ctx.Process(
                target=run_one,
                args=(backbone, size, args.steps, args.batch_size, args.threads, queue),
            )
            proc.start()
            result = queue.get()
            proc.join()
            results.append(result)
            r = result
            cuda = f", peak CUDA {r['peak_cuda_mib']:.0f} MiB" if r["peak_cuda_mib"] else ""
            print(
                f"{backbone:10s} {size:5s} {r['device']:4s} {r['parameters'] / 1e6:6.2f} M "
                f"params, {r['points_per_scan']:6d} pts/scan, batch {args.batch_size}: "
                f"{r['samples_per_s']:7.3f} samples/s ({r['seconds_per_step']:.2f} s/step), "
                f"peak RSS {r['peak_rss_mib']:.0f} MiB{cuda}",
                flush=True,
            )
    if args.output:
        args.output.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
