"""Validation median KL(Y || Y_hat) of the scan-only, hybrid and map-aware models on a tiny
simulated dataset: training drives 00-02, validation drives 03-04 (demo settings, fewer trials).

    .venv/bin/python benchmarks/map_aware_kl.py OUT_DIR [N_SCANS N_TRIALS SEED EPOCHS]
        [--variants scan-only,hybrid,map-aware,hybrid+map]  (default all)

A second run over the same OUT_DIR reuses the drives and tables (generation skips what exists).

Only training and validation drives are simulated; the validation split also stands in for the
test split train_model asks for, so the numbers are validation numbers (early stopping included).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.generation import job as generate
from neucov.learning.data import TrainingData
from neucov.learning.fit import load_data, train_model
from neucov.learning.inference import metrics_of
from neucov.learning.loop import evaluate_split
from neucov.sim import SimConfig, simulate_sequence
from neucov.store import CovarianceStore

TRAIN, VAL = ("00", "01", "02"), ("03", "04")


def main(
    out: Path,
    n_scans: int = 30,
    n_trials: int = 10,
    train_seed: int = 0,
    epochs: int = 3,
    only: str = "",
) -> None:
    torch.set_num_threads(1)
    base = {
        "seed": 0,
        "local_map": {"n_prev": 10, "n_next": 5, "map_voxel_m": 1.0, "scan_voxel_m": 0.3,
                      "edge_policy": "partial", "pose_noise_m": 0.01, "pose_noise_deg": 0.05,
                      "map_draws": 5},
        "perturbation": {"regime": "deployment", "n_trials": n_trials,
                         "sigma_m": [0.018, 0.013, 0.009], "sigma_deg": [0.03, 0.02, 0.03]},
        "icp": {"engine": "fast", "max_correspondence_m": 1.0, "max_iterations": 30},
        "generation": {"icp_threads": 1},
        "model": {"backbone": "cylinder3d", "size": "small", "covariance_from": "bottleneck",
                  "scan_voxel_m": 0.5},
        "train": {"epochs": epochs, "batch_size": 8, "samples_per_epoch": 64, "lr": 3.0e-3,
                  "patience": 4, "sampling": "tempered", "sampling_gamma": 0.5,
                  "sampling_uniform_mix": 0.1, "early_stopping": "median_kl",
                  "kl_direction": "target_to_prediction", "n_plot_scans": 0, "num_threads": 1,
                  "seed": train_seed},
    }  # fmt: skip
    cfg = build_config(base)
    sim = out / "sim"
    roots = {name: str(out / "tables" / name) for name in generate.TABLES}
    t0 = time.perf_counter()
    for seq in TRAIN + VAL:
        if not (sim / "sequences" / seq).is_dir():
            settings = SimConfig(n_scans=n_scans, seed=0, scan_rate_hz=10.0, speed_mps=10.0,
                                 n_azimuth=1024, varied_routes=True)  # fmt: skip
            simulate_sequence(sim, seq, settings)
        reader = KittiOdometryReader(sim, seq)
        frames = tuple(f for f in reader.frames if reader.has_scan(f))
        split = "train" if seq in TRAIN else "val"
        generate.process_shard(
            reader, generate.Shard(seq, frames, (split,) * len(frames)), cfg, roots
        )
        print(f"generated {seq}: {len(frames)} frames, {time.perf_counter() - t0:.0f} s",
              flush=True)  # fmt: skip
    store = CovarianceStore(roots)
    variants = {
        "scan-only": {"closed_form_input": "none", "map_features": False},
        "hybrid": {"closed_form_input": "hessian", "map_features": False},
        "map-aware": {"closed_form_input": "none", "map_features": True},
        "hybrid+map": {"closed_form_input": "hessian", "map_features": True},
    }
    data = load_data(store, lambda s: KittiOdometryReader(sim, s), cfg)
    Y_mean = np.broadcast_to(data["train"].Y.mean(axis=0), data["val"].Y.shape)
    m = metrics_of(np.ascontiguousarray(Y_mean), data["val"].Y)
    print(f"training mean covariance: val median KL(Y||Y_hat) {m.kl_target_median:.3f} "
          f"mean {m.kl_target:.3f}", flush=True)  # fmt: skip
    for name, model in variants.items():
        if only and name not in only.split(","):
            continue
        vcfg = build_config({**base, "model": {**base["model"], **model}})
        data = load_data(store, lambda s: KittiOdometryReader(sim, s), vcfg)
        data = TrainingData({**data.splits, "test": data["val"]}, data.skipped, data.config_hash)
        t = time.perf_counter()
        trained = train_model(
            data, vcfg, out / "ckpt" / f"{name}-{train_seed}-{epochs}", resume=False
        )
        _, m, _ = evaluate_split(trained.model, data["val"], trained.preparer, vcfg.train)
        print(f"{name}: n_train {len(data['train'])} n_val {len(data['val'])} val median "
              f"KL(Y||Y_hat) {m.kl_target_median:.3f} mean {m.kl_target:.3f} "
              f"({time.perf_counter() - t:.0f} s)", flush=True)  # fmt: skip


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="folder for the drives, tables and models")
    ap.add_argument("numbers", type=int, nargs="*", help="N_SCANS N_TRIALS SEED EPOCHS")
    ap.add_argument("--variants", default=None, help="comma-separated subset (default all)")
    a = ap.parse_args()
    if len(a.numbers) > 4:
        ap.error("at most four numbers: N_SCANS N_TRIALS SEED EPOCHS")
    main(a.out, *a.numbers, *([a.variants] if a.variants else []))
