"""KITTI 00 (the sample's frames 0-40): deployment-regime covariances and Table 3, as library
calls; docs/kitti.md's numbers come from this script.

    .venv/bin/python scripts/kitti_deployment.py [KITTI_ROOT] [OUT_DIR] [--model URI]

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

With ``--model URI`` (an MLflow model URI such as models:/neucov-covariance-hybrid/1, tracking
URI from --tracking-uri or MLFLOW_TRACKING_URI; or a model folder) the filter also runs the
logged covariance model's rows predicted (calibrated), predicted_uncalibrated and untrained (its
starting point). The model is loaded from its plain files (flows.tracking.load_scan_model) and
the local-map and ICP settings become the ones its model.json records, the settings its inputs
(the scan's reduction, a hybrid's closed form at the ICP result) were computed with in
training; every row then uses them. A model trained on simulated drives evaluated here is
sim-to-real, and the result file, docs/results/kitti_sim_to_real_<date>.json, says so.
"""

import argparse
import datetime as dt
import json
import os
import platform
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
from neucov.evaluation.report_header import commit_label
from neucov.evaluation.strategies import StrategyCovariances
from neucov.generation import job as generate
from neucov.learning.predictor import ScanCovarianceModel, SequencePredictor
from neucov.learning.table2 import kl_per_scan, trial_halves
from neucov.sql import connect
from neucov.store import CovarianceStore

DRAWS = 5
#: The rows of a logged covariance model (neucov.evaluation.strategies.MODEL_STRATEGIES).
MODEL_ROWS = ["untrained", "predicted_uncalibrated", "predicted"]
#: The row of the trials on the filter's own map alone (draw 0): the library's oracle_own_map is
#: the table's Y over all draws.
DRAW0_ROW = "oracle_draw0"

BASE = {
    "local_map": {"n_prev": 10, "n_next": 5, "map_voxel_m": 1.0, "scan_voxel_m": 0.2,
                  "edge_policy": "partial", "pose_noise_m": 0.01, "pose_noise_deg": 0.05,
                  "map_draws": DRAWS},
    "icp": {"engine": "fast", "max_correspondence_m": 1.0, "max_iterations": 30},
    "generation": {"icp_threads": 2, "store_trials": True, "shard_size": 100},
    "kalman": {"gyro_noise_radps": 0.03, "accel_noise_mps2": 0.1, "cov_floor_m": 0.002,
               "cov_floor_rad": 0.0002, "use_reader_imu": False},
}  # fmt: skip


def main(
    kitti: Path,
    out: Path,
    model: ScanCovarianceModel | None = None,
    seeds: int = 5,
    trained_on: str | None = None,
    result_name: str | None = None,
) -> None:
    """``trained_on``: the dataset the model was trained on (its run's neucov.dataset tag);
    ``result_name``: the result file's name before its date (default kitti_deployment, or
    kitti_sim_to_real with a model)."""
    reader = KittiOdometryReader(kitti, "00")
    frames = [f for f in reader.frames if reader.has_scan(f)]
    print("frames", frames[0], frames[-1], len(frames))
    base = BASE if model is None else model_settings(BASE, model)
    cfg0 = build_config(base)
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
        "strategies": ["fixed_test_mean", "oracle_own_map", "hessian", "hessian_icp"]
        + (MODEL_ROWS if model is not None else []),
        "floor_sensitivity": [0.25, 4.0],
        "seeds": list(range(seeds)),
    }
    cfg = build_config(deep_update(base, {"perturbation": perturbation, "kalman": kalman}))
    predictor = None if model is None else SequencePredictor(model, lambda seq: reader)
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
            predictor=predictor,
        )  # fmt: skip
        prepared = with_draw_oracles(prepared, table.frames, own, other, settings)
        ev = replace(filter_sequence(prepared, settings), seed=seed)
        rows += [{**r, "sequence": "00"} for r in kf_rows(ev, h, model_uri(model))]
        ev = replace(filter_sequence(prepared, cfg.kalman), seed=seed)
        rows += [
            {**r, "sequence": "00", "strategy": "fixed_configured_imu_model"}
            for r in kf_rows(ev, h)
            if r["strategy"] == "fixed_test_mean"
        ]
    summary = run_summary(rows)
    print(f"filter IMU model (matched) per seed, gyro rad/s / accel m/s^2: {noise_models}")
    print(summary_markdown(summary))
    print()
    print(table_markdown(rows))
    if model is not None:
        for name in MODEL_ROWS:
            if name in summary:
                summary[name] = {
                    **summary[name],
                    "model_trained_on": trained_on,
                    "evaluated_on": "kitti",
                    "sim_to_real": trained_on == "sim",
                }
    write_result(cfg, h, err, summary, rows, noise_models, model, trained_on, result_name)


def model_settings(base: dict, model: ScanCovarianceModel) -> dict:
    """``base`` with the local-map and ICP settings the model records (those its inputs were
    computed with in training), but this script's number of map draws (the oracles' design);
    ``base`` as it is where the model records none."""
    recorded = model.settings or {}
    settings = {k: dict(recorded[k]) for k in ("local_map", "icp") if k in recorded}
    settings.get("local_map", {}).pop("map_draws", None)
    return deep_update(base, settings)


def model_uri(model: ScanCovarianceModel | None) -> str | None:
    return None if model is None else model.uri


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
    """The prepared sequence with two more strategies: oracle_draw0 (the trials on the filter's
    own map) and oracle_other_draws (floored like every strategy), per measured frame."""
    row = {int(f): i for i, f in enumerate(table_frames)}
    idx = np.flatnonzero(prepared.measured)
    measured = [int(prepared.frames[k]) for k in idx]
    floor = np.diag(settings.floor_variances())
    strategies, sigmas = list(prepared.strategies), list(prepared.sigmas)
    for name, Y in ((DRAW0_ROW, own), ("oracle_other_draws", other)):
        C = check_positive_definite(name, "00", measured, Y[[row[f] for f in measured]] + floor)
        sig = np.full((len(prepared.frames), 6, 6), np.nan)
        sig[idx] = C
        strategies.append(StrategyCovariances(name, C))
        sigmas.append(sig)
    return replace(prepared, strategies=tuple(strategies), sigmas=tuple(sigmas),
                   covariance_at=prepared.covariance_at + (None, None))  # fmt: skip


def write_result(
    cfg,
    config_hash,
    err,
    summary,
    rows,
    noise_models,
    model=None,
    trained_on=None,
    result_name=None,
) -> Path:
    repo = Path(__file__).resolve().parents[1]
    commit = commit_label()
    now = dt.datetime.now(dt.UTC)
    name = result_name or ("kitti_deployment" if model is None else "kitti_sim_to_real")
    out = repo / "docs" / "results" / f"{name}_{now:%Y-%m-%d}.json"
    n_seeds = len(cfg.kalman.seeds)
    what = f"KITTI 00 frames 0-40, deployment regime, Kalman filter over {n_seeds} IMU seeds"
    if model is not None:
        what += (
            f"; rows {', '.join(MODEL_ROWS)} from the logged model {model.uri}, trained on the "
            f"{trained_on!r} dataset"
            + (" (simulated drives: sim-to-real)" if trained_on == "sim" else "")
            + ", evaluated with the local-map and ICP settings its model.json records"
        )
    doc = {
        "what": what,
        "script": "scripts/kitti_deployment.py",
        "config_hash": config_hash,
        "commit": commit,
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
    if model is not None:
        doc["model"] = {
            "uri": model.uri,
            "trained_on": trained_on,
            "evaluated_on": "kitti",
            "sim_to_real": trained_on == "sim",
            "regime": model.regime,
            "closed_form_input": model.closed_form_input,
            "calibration_scale": model.calibration_scale,
            "recorded_settings": model.settings,
            "rows": MODEL_ROWS,
        }
    out.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    print("wrote", out)
    return out


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("kitti", nargs="?", type=Path,
                   default=Path(__file__).resolve().parents[2] / "shared" / "kitti",
                   help="the KITTI odometry root (sequences/00, poses/00.txt)")  # fmt: skip
    p.add_argument("out", nargs="?", type=Path, default=Path("data/kitti_deployment"),
                   help="scratch data root of the generated tables")  # fmt: skip
    p.add_argument("--model", default=None,
                   help="a logged covariance model (MLflow model URI or model folder)")  # fmt: skip
    p.add_argument("--tracking-uri", default=None,
                   help="its MLflow tracking URI (default: MLFLOW_TRACKING_URI)")  # fmt: skip
    p.add_argument("--seeds", type=int, default=5, help="IMU-noise seeds 0..N-1 (default 5)")
    p.add_argument("--result-name", default=None,
                   help="result file docs/results/NAME_<date>.json (default kitti_deployment, "
                   "with --model kitti_sim_to_real)")  # fmt: skip
    return p.parse_args(argv)


def load_model(uri: str, tracking_uri: str | None) -> ScanCovarianceModel:
    """The logged model from its plain files (nothing it ships runs)."""
    if tracking_uri:
        os.environ["MLFLOW_TRACKING_URI"] = tracking_uri
    from neucov.flows import tracking

    return tracking.load_scan_model(uri)


def training_dataset(uri: str) -> str | None:
    """The dataset a logged model was trained on (its run's neucov.dataset tag: "sim" for
    simulated drives), None when the model has no run here (a bare folder)."""
    import mlflow

    try:
        info = mlflow.models.get_model_info(uri)
        return mlflow.MlflowClient().get_run(info.run_id).data.tags.get("neucov.dataset")
    except Exception:  # MLflow raises several types for a folder outside any run
        return None


if __name__ == "__main__":
    args = parse_args(sys.argv[1:])
    model = None if args.model is None else load_model(args.model, args.tracking_uri)
    trained_on = None if args.model is None else training_dataset(args.model)
    print("model", args.model, "trained on", trained_on)
    main(args.kitti, args.out, model, args.seeds, trained_on, args.result_name)
