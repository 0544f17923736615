"""`neucov_pipeline`: the whole DAG on one sequence, each stage a flow of its own.

simulate (the built-in LiDAR simulator; skipped for a dataset that already holds the sequence with
the same parameters) -> generate_covariances -> train_covariance_model -> evaluate_covariance_model
(Table 2) -> evaluate_kalman (Table 3) -> summary. Stages talk only through the catalog, so each
can also run alone (`neucov generate`, `neucov train`, ...).
"""

import json
import time
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact

from neucov.flows.catalog import Catalog
from neucov.flows.evaluate import evaluate_kalman
from neucov.flows.generate import generate_covariances
from neucov.flows.report import build_report
from neucov.flows.spec import RunSpec, run_namer
from neucov.flows.train import evaluate_covariance_model, train_covariance_model


@task(name="simulate_sequence", task_run_name="simulate {sequence}")
def simulate_task(spec: RunSpec, sequence: str) -> dict[str, Any]:
    from neucov.sim import simulate_sequence

    sim = spec.cfg.sim
    root = spec.catalog().path(spec.dataset)
    info = root / "sequences" / sequence / "sim_info.json"
    if info.is_file() and json.loads(info.read_text()).get("parameters") == sim.parameters():
        get_run_logger().info("sequence %s already simulated with these parameters", sequence)
        return {"simulated": False, "root": str(root)}
    last = [0.0]

    def progress(done: int, total: int) -> None:
        if time.monotonic() - last[0] > 5 or done == total:
            last[0] = time.monotonic()
            get_run_logger().info("simulated %d/%d scans", done, total)

    result = simulate_sequence(root, sequence, sim, progress=progress)
    return {
        "simulated": True,
        "root": str(root),
        "segments": {k: len(v) for k, v in result.segments.items()},
        "seconds": result.seconds,
    }


@task(name="measure_regime", task_run_name="regime {sequence}")
def measure_regime_task(spec: RunSpec, sequence: str) -> dict[str, Any]:
    """The filter's one-step prediction error on a training sequence (the deployment regime's
    start distribution), against the configured one; a JSON file and a plot in the reports."""
    from neucov import evaluation
    from neucov.evaluation import chain_prediction_errors, plot_prediction_error

    catalog, cfg, dataset = spec.catalog(), spec.cfg, spec.dataset
    reader = catalog.open_sequence(dataset, sequence)
    frames = evaluation.evaluation_frames(reader)
    motion = evaluation.motion_input(
        reader, frames, cfg.kalman, oxts_root=catalog.entry(dataset).get("oxts_root"),
        seed=cfg.seed,
    )  # fmt: skip
    error = chain_prediction_errors(
        reader, evaluation.make_localizer(reader, cfg), motion, frames, cfg.kalman.gravity_mps2
    )
    folder = catalog.path("reports") / "regime" / cfg.result_hash()
    plot = plot_prediction_error(error, folder / f"prediction_error_{sequence}.png")
    out = {
        "sequence": sequence,
        "n_steps": len(error.errors),
        "measured_sigma_m": error.sigma_m,
        "measured_sigma_deg": error.sigma_deg,
        "configured_sigma_m": list(cfg.perturbation.sigma_m),
        "configured_sigma_deg": list(cfg.perturbation.sigma_deg),
        "cov": error.cov.tolist(),
        "plot": str(plot),
    }
    (folder / f"prediction_error_{sequence}.json").write_text(json.dumps(out, indent=1))
    get_run_logger().info(
        "one-step prediction error on %s: sigma %s m, %s deg (configured %s m, %s deg)",
        sequence, [round(v, 4) for v in error.sigma_m], [round(v, 3) for v in error.sigma_deg],
        out["configured_sigma_m"], out["configured_sigma_deg"],
    )  # fmt: skip
    return out


def split_sequences(catalog: Catalog, dataset: str, sequences: list[str], cfg) -> dict[str, list]:
    """Which sequences hold each split under the configured plan ("train", "val", "test"), and
    "held_out_test": the sequences whose every planned frame is a test frame."""
    from neucov.generation import job as generate
    from neucov.generation.splits import plan_splits

    candidates = {
        seq: generate.candidate_frames(
            catalog.open_sequence(dataset, seq), None, cfg.local_map.n_prev,
            cfg.local_map.n_next, cfg.local_map.edge_policy,
        )
        for seq in sequences
    }  # fmt: skip
    plan = plan_splits(candidates, cfg.split, cfg.local_map.n_prev, cfg.local_map.n_next)
    by_seq: dict[str, set[str]] = {}
    for (seq, _), name in plan.assignment.items():
        by_seq.setdefault(seq, set()).add(name)
    out = {name: sorted(s for s, v in by_seq.items() if name in v) for name in plan.counts}
    out["held_out_test"] = sorted(s for s, v in by_seq.items() if v == {"test"})
    return out


@flow(
    name="neucov_pipeline",
    log_prints=True,
    flow_run_name=run_namer("pipeline", lambda p: str(p.get("sequence"))),
)
def neucov_pipeline(
    spec: RunSpec = RunSpec(), sequence: str | None = None, simulate: bool = True
) -> dict[str, Any]:
    """Run every stage and return the summary (Tables 2 and 3, where to look).

    The sequences are ``sequence`` alone when given, else the profile's ``sim.sequences``. The
    Kalman stage runs on the held-out test sequences of the split plan (the sequences whose
    every frame is a test frame), or on the processed sequences when none is held out. The
    spec is resolved once here; every stage gets the resolved spec.
    """
    spec = spec.resolved()
    catalog, cfg, dataset = spec.catalog(), spec.cfg, spec.dataset
    sequences = [sequence] if sequence else list(cfg.sim.sequences)
    stages: dict[str, float] = {}
    compared = [m for m in cfg.train.compare_closed_form_inputs if m != cfg.model.closed_form_input]
    n_stages = 6 + (cfg.perturbation.regime == "deployment") + len(compared)

    def stage(name: str, fn, *args, **kwargs):
        print(f"[neucov] stage {len(stages) + 1}/{n_stages}: {name}")
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        stages[name] = time.perf_counter() - t0
        return out

    if simulate:

        def simulate_all():
            return [simulate_task(spec, seq) for seq in sequences]

        stage(f"simulate {len(sequences)} sequence(s)", simulate_all)
    else:
        stages["simulate (skipped)"] = 0.0
    held = split_sequences(catalog, dataset, sequences, cfg)
    regime = None
    if cfg.perturbation.regime == "deployment":
        regime = stage(
            "measure the deployment regime (one-step prediction error)",
            measure_regime_task,
            spec,
            held["train"][0],
        )
    generated = stage("generate covariances", generate_covariances, spec=spec, sequences=sequences)
    trained = stage("train covariance model", train_covariance_model, spec=spec)
    for method in compared:
        stage(
            f"train the comparison model (closed_form_input {method})",
            train_covariance_model,
            spec=spec.with_config(model={"closed_form_input": method}),
        )
    models = stage("evaluate model (Table 2)", evaluate_covariance_model, spec=spec)
    kalman_sequences = held["held_out_test"] or sequences
    kf_rows = stage(
        "Kalman filter (Table 3)",
        evaluate_kalman,
        spec=spec,
        sequences=kalman_sequences,
        model_uri=trained["model_uri"],
    )
    kf_hash = kf_rows[0]["config_hash"] if kf_rows else None
    stage("report (Tables 2 and 3, figures)", build_report, catalog, cfg, dataset, None, kf_hash)
    summary = pipeline_summary(
        catalog, generated, trained, models, kf_rows, stages, cfg, held, kalman_sequences, regime
    )
    create_markdown_artifact(markdown=summary, key="neucov-pipeline", description="Summary")
    return {
        "markdown": summary,
        "generated": {k: v for k, v in generated.items() if k != "markdown"},
        "model_uri": trained["model_uri"],
        "table2": models["markdown"],
        "kf_rows": kf_rows,
        "stage_seconds": stages,
        "splits": held,
        "regime": regime,
    }


def pipeline_summary(
    catalog: Catalog,
    generated,
    trained,
    models,
    kf_rows,
    stages,
    cfg=None,
    held=None,
    kalman_sequences=(),
    regime=None,
) -> str:
    from neucov.evaluation import run_summary, summary_markdown, table_markdown

    ran = [r for r in kf_rows if r.get("skipped_reason") is None]
    table3 = table_markdown(ran)
    if len({(r.get("sequence"), r.get("seed")) for r in ran}) > 1:
        table3 = (
            f"Over {len({(r.get('sequence'), r.get('seed')) for r in ran})} runs (held-out "
            f"sequences {list(kalman_sequences)} x seeds), mean and 95% t-interval:\n\n"
            + summary_markdown(run_summary(ran))
            + "\n\nPer run:\n\n"
            + table3
        )
    setup = []
    if cfg is not None:
        p = cfg.perturbation
        setup.append(
            f"Regime `{p.regime}`: trials start from N(0, diag({list(p.sigma_m)} m, "
            f"{list(p.sigma_deg)} deg)), {p.n_trials} per scan. Split mode `{cfg.split.mode}`"
            + (f": train {held['train']}, val {held['val']}, test {held['test']}." if held else ".")
        )
    if regime:
        sig_m = [round(v, 4) for v in regime["measured_sigma_m"]]
        sig_deg = [round(v, 3) for v in regime["measured_sigma_deg"]]
        setup.append(
            f"Measured one-step prediction error of the filter on {regime['sequence']} "
            f"({regime['n_steps']} steps): sigma {sig_m} m, {sig_deg} deg (plot {regime['plot']})."
        )
    skipped = [
        f"- {r['strategy']}: skipped, {r['skipped_reason']}"
        for r in kf_rows
        if r.get("skipped_reason")
    ]
    tracking = catalog.tracking_uri
    reports = catalog.path("reports")
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in stages.items())
    return "\n".join(
        [
            "# neucov pipeline",
            "",
            *setup,
            "",
            f"Covariances: {generated['done']} scans done, {generated['failed']} failed, "
            f"{generated['skipped']} already there (config `{generated['config_hash']}`), "
            f"splits {generated['splits']}.",
            f"Model: {trained['model_uri']} (best validation KL {trained['best_val_kl']:.4g}, "
            f"test KL {trained['test_kl']:.4g}).",
            "",
            "## Table 2: covariance prediction on the test split"
            + (f" (regime {cfg.perturbation.regime})" if cfg is not None else ""),
            "",
            models["markdown"],
            "",
            "## Table 3: Kalman filter with each measurement covariance"
            + (f" (held-out sequences {list(kalman_sequences)})" if kalman_sequences else ""),
            "",
            table3,
            *skipped,
            "",
            f"Stage times: {timing}.",
            "",
            "## Where to look next",
            "",
            f"- MLflow runs and the registered model: `mlflow ui --backend-store-uri {tracking}` "
            "(then http://127.0.0.1:5000)",
            '- SQL over the tables: `neucov sql "SELECT sequence, frame, cov_std_axes(cov) FROM '
            'covariances ORDER BY cov_std(cov, 0) DESC LIMIT 10"`',
            '- failures: `neucov sql "SELECT * FROM failures"`; Kalman results: '
            '`neucov sql "SELECT strategy, ade_m, fde_m, nees_mean, nis_mean FROM kf_results"`',
            f"- plots: {reports}/ (trajectories, errors, ellipses) and the MLflow artifacts",
            f"- the report from the tables: {reports}/report/report.md (`neucov report`)",
        ]
    )
