"""The paper's ablation (Table 2) on the simulator: three backbones over training seeds.

    .venv/bin/python scripts/paper_ablation.py [--data-root /tmp/ablation_data]
        [--seeds 0 1 2] [--out docs/results/paper_ablation_<date>.json]
    .venv/bin/python scripts/paper_ablation.py --table docs/results/paper_ablation_<date>.json

Runs the `neucov` CLI, as a user would, on the `demo-paper` profile (the paper's start
distribution, 1 m / 5 deg): simulates its drives and generates their covariances (each skipped
when already there: the tables are idempotent), pre-trains Cylinder3D on the simulator's
segmentation labels once, then trains PointNet++, Cylinder3D and Cylinder3D from the pre-trained
backbone with each seed (`--set train.seed=N`, the profile's epochs). Every model is scored on
the test split by Table 2 (neucov.learning.scoring.evaluate_model, as `neucov evaluate-model`),
beside the baselines that table computes: the zero matrix (the floor alone), the calibrated
Hessian at the ICP result, the training mean covariance and the Monte Carlo noise reference.
The result file holds every run, each variant's mean and 95% t-interval over seeds, the
baselines, what the test targets are made of (wrong minima; the trials' spread against their
mean's b b^T), the config hash, commit, date and machine. Finished trainings are kept in
``<data-root>/paper_ablation_runs.json`` and not run again.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PROFILE = "demo-paper"
#: variant -> (label, extra --set overrides, pre-trained start)
VARIANTS = {
    "pointnet2": ("PointNet++", ["model.backbone=pointnet2"], False),
    "cylinder3d": ("Cylinder3D", ["model.backbone=cylinder3d"], False),
    "cylinder3d-pretrained": ("Cylinder3D pretrained", ["model.backbone=cylinder3d"], True),
}
PAPER_KL = {"pointnet2": 7.435, "cylinder3d": 6.612, "cylinder3d-pretrained": 6.173}
#: Table 2 row label prefix -> baseline key in the result file
BASELINES = {
    "zero (the floor alone)": "zero",
    "Hessian at the ICP result x": "hessian_icp_calibrated",
    "mean covariance (train)": "train_mean",
    "noise reference (MC half vs half)": "noise_reference",
}
METRICS = (
    "kl_median", "kl", "kl_bare_median", "kl_bare_mean", "kl_target_median", "kl_target_mean",
    "mae", "mae_x", "mae_y", "mae_yaw",
)  # fmt: skip
#: A trial whose translation error is above this ended in a wrong minimum (docs/science.md).
WRONG_MINIMUM_M = 0.5


def neucov(data_root: Path, *args: str) -> str:
    """Run the CLI; returns its stdout (stderr passes through), raises on a non-zero exit."""
    cmd = [str(Path(sys.executable).with_name("neucov")), "--data-root", str(data_root), *args]
    print("$", " ".join(cmd[1:]), flush=True)
    env = {**os.environ, "COLUMNS": "400", "TERM": "dumb"}  # no wrapped URIs
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
    print(proc.stdout[-3000:], flush=True)
    if proc.returncode != 0:
        raise SystemExit(f"{cmd[2:]} exited {proc.returncode}")
    return proc.stdout


def generate(data_root: Path, cfg) -> dict[str, float]:
    """Simulate the profile's drives that are not there with these parameters, then generate
    (the generation job skips rows already written for the config hash)."""
    seconds = {}
    root = data_root / "sim" / "sequences"
    missing = [
        s
        for s in cfg.sim.sequences
        if not (root / s / "sim_info.json").is_file()
        or json.loads((root / s / "sim_info.json").read_text()).get("parameters")
        != cfg.sim.parameters()
    ]
    t0 = time.perf_counter()
    if missing:
        neucov(
            data_root, "simulate", "--profile", PROFILE, *[a for s in missing for a in ("-s", s)]
        )
    seconds["simulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    neucov(data_root, "generate", "--profile", PROFILE)
    seconds["generate"] = time.perf_counter() - t0
    return seconds


def model_uri(stdout: str, pattern: str) -> str:
    found = re.findall(pattern, stdout)
    if not found:
        raise SystemExit(f"no model URI in the command's output (pattern {pattern!r})")
    return found[-1]


def t_interval(values: list[float]) -> dict[str, float]:
    """Mean and the 95% Student-t interval of the mean over seeds."""
    import numpy as np
    from scipy import stats

    x = np.asarray([v for v in values if v == v], dtype=np.float64)
    n = len(x)
    mean = float(x.mean()) if n else float("nan")
    if n < 2:
        return {"n": n, "mean": mean, "lo": float("nan"), "hi": float("nan")}
    half = float(stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / np.sqrt(n))
    return {"n": n, "mean": mean, "lo": mean - half, "hi": mean + half}


def target_structure(data_root: Path, cfg, keys) -> dict[str, float]:
    """What the test targets are made of, from their trials: the share of trials whose
    translation error exceeds WRONG_MINIMUM_M (a wrong minimum) and of scans with one; over the
    other (converged) trials, the translation RMS error, the share of Y's translation trace
    that is the trials' spread about their mean (the rest is the mean's b b^T, the scan's error
    against its map), and the share of the largest eigenvalue in Y's trace (medians over
    scans)."""
    import numpy as np

    from neucov.flows.catalog import Catalog
    from neucov.sql import connect

    catalog = Catalog.load(None, data_root)
    con = connect({"trials": catalog.table_uri("trials")})
    rows = con.execute(
        "SELECT sequence, frame, xi_err FROM trials WHERE config_hash = ? "
        "ORDER BY sequence, frame, trial",
        [cfg.result_hash()],
    ).fetchall()
    con.close()
    wanted = {(str(s), int(f)) for s, f in keys}
    per_scan: dict[tuple[str, int], list] = {}
    for seq, frame, xi in rows:
        if (str(seq), int(frame)) in wanted:
            per_scan.setdefault((str(seq), int(frame)), []).append(xi)
    n_trials = n_wrong = n_scans_wrong = 0
    rms_m, spread_share, top_share = [], [], []
    for xi in per_scan.values():
        xi = np.asarray(xi, dtype=np.float64)
        wrong = np.linalg.norm(xi[:, :3], axis=1) > WRONG_MINIMUM_M
        n_trials, n_wrong = n_trials + len(xi), n_wrong + int(wrong.sum())
        n_scans_wrong += bool(wrong.any())
        ok = xi[~wrong]
        if len(ok) < 3:
            continue
        Y = ok.T @ ok / (len(ok) - 1)
        centred = np.cov(ok.T)
        rms_m.append(np.sqrt(np.trace(Y[:3, :3]) / 3))
        spread_share.append(np.trace(centred[:3, :3]) / np.trace(Y[:3, :3]))
        eig = np.linalg.eigvalsh(Y)
        top_share.append(eig[-1] / eig.sum())
    return {
        "wrong_minimum_threshold_m": WRONG_MINIMUM_M,
        "n_scans": len(per_scan),
        "n_trials": n_trials,
        "wrong_minimum_trial_share": n_wrong / n_trials if n_trials else float("nan"),
        "wrong_minimum_scan_share": n_scans_wrong / len(per_scan) if per_scan else float("nan"),
        "converged_translation_rms_m_median": float(np.median(rms_m)),
        "converged_translation_rms_m_p10_p90": np.percentile(rms_m, [10, 90]).tolist(),
        "converged_spread_share_of_translation_trace_median": float(np.median(spread_share)),
        "converged_largest_eigenvalue_share_median": float(np.median(top_share)),
    }


def row_numbers(row) -> dict[str, float]:
    return {m: float(getattr(row, m)) for m in METRICS} | {
        "n_scans": int(row.n_scans),
        "n_invalid": int(row.n_invalid),
    }


def score(data_root: Path, cfg, uris: dict[str, str]):
    """Table 2 of the named models (write=False: the predictions table is left alone)."""
    from neucov.flows import tracking
    from neucov.flows.catalog import Catalog
    from neucov.learning import evaluate_model
    from neucov.learning.table2 import frame_segments

    catalog = Catalog.load(None, data_root)
    tracking.use_catalog(catalog)
    models = {name: tracking.load_scan_model(uri, catalog) for name, uri in uris.items()}
    return evaluate_model(
        catalog.store(),
        lambda seq: catalog.open_sequence("sim", seq),
        cfg,
        models,
        segments_for=lambda seq: frame_segments(catalog.path("sim"), seq),
        write=False,
    )


#: The markdown table's columns: (header, metric)
TABLE_COLUMNS = (
    ("KL median", "kl_median"),
    ("KL mean", "kl"),
    ("KL(Y‖Ŷ) median", "kl_target_median"),
    ("KL(Y‖Ŷ) mean", "kl_target_mean"),
    ("MAE", "mae"),
)


def markdown(doc: dict) -> str:
    """The result file as a table: each variant's mean over seeds with its 95% interval, then
    the baselines and the noise reference, the paper's KL on the side."""

    def g(v: float) -> str:
        return "nan" if v != v else f"{v:.4g}"

    lines = [
        "| method | " + " | ".join(h for h, _ in TABLE_COLUMNS) + " | paper KL |",
        "|---|" + "---|" * (len(TABLE_COLUMNS) + 1),
    ]
    for v in doc["variants"].values():
        cells = [f"{g(v[m]['mean'])} [{g(v[m]['lo'])}, {g(v[m]['hi'])}]" for _, m in TABLE_COLUMNS]
        lines.append(
            f"| {v['label']} ({len(v['seeds'])} seeds) | "
            + " | ".join(cells)
            + f" | {v['paper_kl']} |"
        )
    for b in doc["baselines"].values():
        lines.append(f"| {b['method']} | " + " | ".join(g(b[m]) for _, m in TABLE_COLUMNS) + " | |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", type=Path, default=Path("/tmp/ablation_data"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--table",
        type=Path,
        default=None,
        help="Print a result file's markdown table; run nothing.",
    )
    args = ap.parse_args()
    if args.table is not None:
        print(markdown(json.loads(args.table.read_text())))
        return

    from neucov.evaluation.report_header import commit_label
    from neucov.flows.catalog import Catalog

    commit = commit_label()  # the code that runs, before any of it does
    data_root = args.data_root.resolve()
    cfg = Catalog.load(None, data_root).config(PROFILE)
    t_start = time.perf_counter()
    seconds = generate(data_root, cfg)
    print(f"generation stage: {seconds}", flush=True)

    cache_file = data_root / "paper_ablation_runs.json"
    cache = json.loads(cache_file.read_text()) if cache_file.is_file() else {}
    if "pretrain" not in cache:
        t0 = time.perf_counter()
        stdout = neucov(data_root, "pretrain", "--profile", PROFILE)
        cache["pretrain"] = {
            "model_uri": model_uri(stdout, r"model URI: (\S+)"),
            "seconds": time.perf_counter() - t0,
        }
        cache_file.write_text(json.dumps(cache, indent=1))
    runs = cache.setdefault("runs", {})
    for seed in args.seeds:  # seed-major: a run cut short still has every variant
        for variant, (_, sets, pretrained) in VARIANTS.items():
            key = f"{variant}/seed{seed}"
            if key in runs:
                continue
            cmd = ["train", "--profile", PROFILE, "--no-resume", "--run-name", f"ablation-{key}"]
            for s in [*sets, f"train.seed={seed}"]:
                cmd += ["--set", s]
            if pretrained:
                cmd += ["--init-from", cache["pretrain"]["model_uri"]]
            t0 = time.perf_counter()
            stdout = neucov(data_root, *cmd)
            runs[key] = {
                "variant": variant,
                "seed": seed,
                "model_uri": model_uri(stdout, r"model (\S+) \(version"),
                "seconds": time.perf_counter() - t0,
            }
            cache_file.write_text(json.dumps(cache, indent=1))

    chosen = {k: r for k, r in runs.items() if r["seed"] in args.seeds}
    table = score(data_root, cfg, {k: r["model_uri"] for k, r in chosen.items()})
    by_method = {r.method: r for r in table.rows}
    rows = []
    for key, run in chosen.items():
        rows.append({**run, **row_numbers(by_method[key])})
    variants = {}
    for variant, (label, _, _) in VARIANTS.items():
        mine = [r for r in rows if r["variant"] == variant]
        variants[variant] = {
            "label": label,
            "paper_kl": PAPER_KL[variant],
            "seeds": [r["seed"] for r in mine],
            **{m: t_interval([r[m] for r in mine]) for m in METRICS},
        }
    baselines = {}
    for row in table.rows:
        for prefix, name in BASELINES.items():
            if row.method.startswith(prefix):
                baselines[name] = {"method": row.method, **row_numbers(row)}
    targets = target_structure(data_root, cfg, table.keys)

    now = dt.datetime.now(dt.UTC)
    out = args.out or REPO / "docs" / "results" / f"paper_ablation_{now:%Y-%m-%d}.json"
    doc = {
        "what": "Table 2 on the demo-paper simulator data (paper regime, 1 m / 5 deg starts): "
        "PointNet++, Cylinder3D and Cylinder3D pre-trained on segmentation labels, each "
        f"trained with seeds {args.seeds}, against the zero matrix, the calibrated Hessian, "
        "the training mean and the Monte Carlo noise reference",
        "command": "python scripts/paper_ablation.py " + " ".join(sys.argv[1:]),
        "metrics": "kl*: KL(N(0, Y_hat) || N(0, Y)) (the paper's direction), floored unless "
        "'bare'; kl_target*: KL(N(0, Y) || N(0, Y_hat)), floored; kl is the mean; mae over the "
        "upper triangle (neucov.learning.scoring.Table2Row). Intervals: mean over seeds and "
        "95% Student-t interval of that mean.",
        "date": now.isoformat(timespec="seconds"),
        "commit": commit,
        "machine": {
            "node": platform.node(),
            "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
        },
        "config_hash": cfg.result_hash(),
        "config": json.loads(cfg.model_dump_json()),
        "n_test_scans": len(table.keys),
        "n_singular_targets": table.n_singular_targets,
        "targets": targets,
        "seconds": {
            **seconds,
            "pretrain": cache["pretrain"]["seconds"],
            "total": time.perf_counter() - t_start,
        },
        "pretrain_model_uri": cache["pretrain"]["model_uri"],
        "variants": variants,
        "baselines": baselines,
        "runs": rows,
        "table2_markdown": table.markdown,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    print(markdown(doc))
    print("wrote", out)


if __name__ == "__main__":
    main()
