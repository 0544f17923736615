"""KITTI 00 (the sample's frames 0-40): deployment-regime covariances and Table 3, as library
calls; the README's KITTI numbers come from this script.

    .venv/bin/python scripts/kitti_deployment.py [KITTI_ROOT] [OUT_DIR]

1. the filter's one-step prediction error on the frames (the ICP chain's starts against ground
   truth) becomes the deployment regime's start sigmas;
2. 30 Monte Carlo trials per scan against a prior map from mapping poses noised 1 cm / 0.05 deg;
3. the Kalman filter with fixed, oracle and Hessian covariances and the floor's sensitivity rows,
   over five IMU-noise seeds (the sample has no OXTS: the IMU is simulated from ground truth).
"""

import sys
import time
from pathlib import Path

import numpy as np

from neucov.config import build_config, deep_update
from neucov.datasets import KittiOdometryReader
from neucov.evaluation import (
    chain_prediction_errors,
    evaluate,
    kf_rows,
    load_table_covariances,
    make_localizer,
    motion_input,
    run_summary,
    summary_markdown,
    table_markdown,
)
from neucov.generation import job as generate
from neucov.learning.table2 import kl_per_scan, trial_halves
from neucov.store import CovarianceStore

BASE = {
    "local_map": {"n_prev": 10, "n_next": 5, "map_voxel_m": 1.0, "scan_voxel_m": 0.2,
                  "edge_policy": "partial", "pose_noise_m": 0.01, "pose_noise_deg": 0.05},
    "icp": {"engine": "fast", "max_correspondence_m": 1.0, "max_iterations": 30},
    "generation": {"icp_threads": 2, "store_trials": True, "shard_size": 100},
    "kalman": {"gyro_noise_radps": 0.03, "accel_noise_mps2": 0.1, "cov_floor_m": 0.002,
               "cov_floor_rad": 0.0002, "use_reader_imu": False},
}  # fmt: skip


def main(kitti: Path, out: Path) -> None:
    reader = KittiOdometryReader(kitti, "00")
    frames = [f for f in reader.frames if reader.has_scan(f)]
    print("frames", frames[0], frames[-1], len(frames))
    cfg0 = build_config(BASE)
    t0 = time.perf_counter()
    motion = motion_input(reader, frames, cfg0.kalman, seed=0)
    err = chain_prediction_errors(
        reader, make_localizer(reader, cfg0), motion, frames, cfg0.kalman.gravity_mps2
    )
    print("one-step prediction error", err.sigma_m, "m", err.sigma_deg, "deg",
          f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
    sigma_m = [round(max(s, 0.005), 4) for s in err.sigma_m]
    sigma_deg = [round(max(s, 0.05), 3) for s in err.sigma_deg]
    perturbation = {"regime": "deployment", "n_trials": 30, "sigma_m": sigma_m,
                    "sigma_deg": sigma_deg}  # fmt: skip
    kalman = {
        "strategies": ["fixed_test_mean", "oracle_own_map", "hessian", "hessian_icp"],
        "floor_sensitivity": [0.25, 4.0],
    }
    cfg = build_config(deep_update(BASE, {"perturbation": perturbation, "kalman": kalman}))
    roots = {name: out / name for name in generate.TABLES}
    shard = generate.Shard("00", tuple(frames), ("test",) * len(frames))
    report = generate.process_shard(reader, shard, cfg, roots)
    print("generated", report.done, "failed", report.failed, "skipped", report.skipped)
    h, engine = cfg.result_hash(), cfg.icp.engine
    store = CovarianceStore({n: str(r) for n, r in roots.items()})
    table = load_table_covariances(store, "00", h, engine)
    even, odd = trial_halves(roots["trials"], [("00", int(f)) for f in table.frames], h)
    kl, bare = kl_per_scan(even, odd), kl_per_scan(even, odd, floored=False)
    print(f"noise reference KL: floored median {np.nanmedian(kl):.3g} mean {np.nanmean(kl):.3g}")
    print(f"noise reference KL: bare median {np.nanmedian(bare):.3g} mean {np.nanmean(bare):.3g}")
    rows = []
    for seed in range(5):
        ev = evaluate(
            reader, make_localizer(reader, cfg), cfg.kalman,
            store=store, config_hash=h, engine_name=engine, seed=seed, regime="deployment",
        )  # fmt: skip
        rows += [{**r, "sequence": "00"} for r in kf_rows(ev, h)]
    print(summary_markdown(run_summary(rows)))
    print()
    print(table_markdown(rows))


if __name__ == "__main__":
    default = Path(__file__).resolve().parents[2] / "shared" / "kitti"
    main(
        Path(sys.argv[1]) if len(sys.argv) > 1 else default,
        Path(sys.argv[2]) if len(sys.argv) > 2 else Path("data/kitti_deployment"),
    )
