"""KITTI 00 (the sample's frames 0-40): deployment-regime covariances and Table 3, as library
calls; docs/kitti.md's numbers come from this script.

    .venv/bin/python scripts/kitti_deployment.py [KITTI_ROOT] [OUT_DIR]

1. the filter's one-step prediction error on the frames (the ICP chain's starts against ground
   truth) becomes the deployment regime's start sigmas;
2. 30 Monte Carlo trials per scan spread over five draws of its prior map (mapping poses noised
   1 cm / 0.05 deg; trial i on draw i mod 5, draw 0 the filter's map);
3. the Kalman filter over five IMU-noise seeds (the sample has no OXTS: the IMU is simulated
   from ground truth, and the filter's IMU model is that IMU's measured noise,
   neucov.evaluation.matched_settings) with the fixed covariance, the Hessian at each ICP
   result, the table's oracle (all five draws), the oracle of the filter's own map (draw 0's
   trials) and the honest oracle (the trials of draws 1-4, maps the filter does not use); the
   fixed filter is also run with the configured IMU model, for comparison.

Writes docs/results/kitti_deployment_<date>.json (rows per seed and strategy, the summary, the
config hash, commit, date and machine).
"""

import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from neucov.config import build_config, deep_update
from neucov.datasets import KittiOdometryReader
from neucov.evaluation import (
    chain_prediction_errors,
    check_positive_definite,
    filter_sequence,
    kf_rows,
    load_table_covariances,
    make_localizer,
    matched_settings,
    motion_input,
    prepare,
    run_summary,
    summary_markdown,
    table_markdown,
)
from neucov.evaluation.strategies import StrategyCovariances
from neucov.generation import job as generate
from neucov.learning.table2 import kl_per_scan, trial_halves
from neucov.sql import connect
from neucov.store import CovarianceStore

DRAWS = 5

BASE = {
    "local_map": {"n_prev": 10, "n_next": 5, "map_voxel_m": 1.0, "scan_voxel_m": 0.2,
                  "edge_policy": "partial", "pose_noise_m": 0.01, "pose_noise_deg": 0.05,
                  "map_draws": DRAWS},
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
        "seeds": [0, 1, 2, 3, 4],
    }
    cfg = build_config(deep_update(BASE, {"perturbation": perturbation, "kalman": kalman}))
    roots = {name: out / name for name in generate.TABLES}
    shard = generate.Shard("00", tuple(frames), ("test",) * len(frames))
    report = generate.process_shard(reader, shard, cfg, roots)
    print("generated", report.done, "failed", report.failed, "skipped", report.skipped)
    h, engine = cfg.result_hash(), cfg.icp.engine
    store = CovarianceStore({n: str(r) for n, r in roots.items()})
    table = load_table_covariances(store, "00", h, engine)
    even, odd = trial_halves(roots["trials"], [("00", int(f)) for f in table.frames], h,
                             map_draws=DRAWS)  # fmt: skip
    kl, bare = kl_per_scan(even, odd), kl_per_scan(even, odd, floored=False)
    print(f"noise reference KL: floored median {np.nanmedian(kl):.3g} mean {np.nanmean(kl):.3g}")
    print(f"noise reference KL: bare median {np.nanmedian(bare):.3g} mean {np.nanmean(bare):.3g}")
    own, other = draw_covariances(roots["trials"], h, table.frames)
    rows, noise_models = [], []
    localizer = make_localizer(reader, cfg)
    for seed in cfg.kalman.seeds:
        settings = matched_settings(cfg.kalman, motion_input(reader, frames, cfg.kalman, seed=seed))
        noise_models.append((settings.gyro_noise_radps, settings.accel_noise_mps2))
        prepared = prepare(
            reader, localizer, settings,
            store=store, config_hash=h, engine_name=engine, seed=seed, regime="deployment",
        )  # fmt: skip
        prepared = with_draw_oracles(prepared, table.frames, own, other, settings)
        ev = replace(filter_sequence(prepared, settings), seed=seed)
        rows += [{**r, "sequence": "00"} for r in kf_rows(ev, h)]
        ev = replace(filter_sequence(prepared, cfg.kalman), seed=seed)
        rows += [
            {**r, "sequence": "00", "strategy": "fixed_configured_imu_model"}
            for r in kf_rows(ev, h)
            if r["strategy"] == "fixed"
        ]
    summary = run_summary(rows)
    print(f"filter IMU model (matched) per seed, gyro rad/s / accel m/s^2: {noise_models}")
    print(summary_markdown(summary))
    print()
    print(table_markdown(rows))
    write_result(cfg, h, err, summary, rows, noise_models)


def draw_covariances(trials_root: Path, config_hash: str, frames) -> tuple[np.ndarray, np.ndarray]:
    """(F, 6, 6) twice: each scan's uncentred Y of the trials on the filter's own map (draw 0,
    trials i with i mod DRAWS == 0) and of the trials on the other draws."""
    con = connect({"trials": str(trials_root)})
    got = con.execute(
        "SELECT frame, trial, xi_err FROM trials WHERE config_hash = ? ORDER BY frame, trial",
        [config_hash],
    ).fetchall()
    con.close()
    by: dict[int, list] = {}
    for frame, trial, xi in got:
        by.setdefault(int(frame), []).append((int(trial), np.asarray(xi, dtype=float)))
    own, other = [], []
    for f in frames:
        trial = np.array([i for i, _ in by[int(f)]])
        xi = np.stack([x for _, x in by[int(f)]])
        a, b = xi[trial % DRAWS == 0], xi[trial % DRAWS != 0]
        own.append(a.T @ a / len(a))
        other.append(b.T @ b / len(b))
    return np.stack(own), np.stack(other)


def with_draw_oracles(prepared, table_frames, own, other, settings):
    """The prepared sequence with two more strategies: oracle_own_map and oracle_other_draws
    (floored like every strategy), per measured frame."""
    row = {int(f): i for i, f in enumerate(table_frames)}
    idx = np.flatnonzero(prepared.measured)
    measured = [int(prepared.frames[k]) for k in idx]
    floor = np.diag(settings.floor_variances())
    strategies, sigmas = list(prepared.strategies), list(prepared.sigmas)
    for name, Y in (("oracle_own_map", own), ("oracle_other_draws", other)):
        C = check_positive_definite(name, "00", measured, Y[[row[f] for f in measured]] + floor)
        sig = np.full((len(prepared.frames), 6, 6), np.nan)
        sig[idx] = C
        strategies.append(StrategyCovariances(name, C))
        sigmas.append(sig)
    return replace(prepared, strategies=tuple(strategies), sigmas=tuple(sigmas),
                   covariance_at=prepared.covariance_at + (None, None))  # fmt: skip


def write_result(cfg, config_hash, err, summary, rows, noise_models) -> Path:
    repo = Path(__file__).resolve().parents[1]
    commit = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                            text=True).stdout.strip()  # fmt: skip
    dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--", "neucov",
                            "scripts"], capture_output=True, text=True).stdout.strip()  # fmt: skip
    now = dt.datetime.now(dt.UTC)
    out = repo / "docs" / "results" / f"kitti_deployment_{now:%Y-%m-%d}.json"
    doc = {
        "what": "KITTI 00 frames 0-40, deployment regime, Kalman filter over five IMU seeds",
        "script": "scripts/kitti_deployment.py",
        "config_hash": config_hash,
        "commit": commit + (" (uncommitted changes)" if dirty else ""),
        "date": now.isoformat(timespec="seconds"),
        "machine": {
            "node": platform.node(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
        },  # fmt: skip
        "config": json.loads(cfg.model_dump_json()),
        "one_step_prediction_error": {"sigma_m": err.sigma_m, "sigma_deg": err.sigma_deg},
        "filter_imu_model_per_seed": [
            {"gyro_noise_radps": g, "accel_noise_mps2": a} for g, a in noise_models
        ],  # fmt: skip
        "summary": summary,
        "rows": rows,
    }
    out.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    print("wrote", out)
    return out


if __name__ == "__main__":
    default = Path(__file__).resolve().parents[2] / "shared" / "kitti"
    main(
        Path(sys.argv[1]) if len(sys.argv) > 1 else default,
        Path(sys.argv[2]) if len(sys.argv) > 2 else Path("data/kitti_deployment"),
    )
