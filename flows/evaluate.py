"""`evaluate_kalman`: the Kalman filter evaluation of sequences, kf_results rows, plots, MLflow.

Reads like the stage: load catalog and config -> one task per sequence (ICP against prior maps,
a filter per covariance strategy, metrics) -> when every sequence is done, write the kf_results
files, the plots and the table, and log the run. Nothing is written when a sequence fails.
"""

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact

from neucov import evaluation
from neucov.config import NeucovConfig
from neucov.evaluation import trajectory_plots as plots
from neucov.evaluation.strategies import NEEDS_MODEL
from neucov.flows import tracking
from neucov.flows.catalog import Catalog
from neucov.flows.spec import RunSpec, run_namer
from neucov.icp.factory import engine_name


def _predictor(
    model_uri: str | None,
    catalog: Catalog,
    dataset: str,
    data_hash: str | None = None,
    variant: str = "scan",
    trust_model_code: bool = False,
) -> Any | None:
    """The MLflow-backed covariance predictor for `model_uri`.

    An explicit URI that does not load is a ConfigError naming it; with no URI the catalog's
    registered model at its per-data alias (the champion trained on `data_hash`'s covariances)
    is used, and None (the strategy is then reported as skipped) when there is none yet.
    The model loads from its plain files unless trusted (`tracking.load_scan_model`); a model
    folder that only loads by running its code is refused whatever the URI.
    """
    from neucov.errors import ConfigError
    from neucov.learning import SequencePredictor
    from neucov.learning.model_files import UntrustedModelError

    tracking.use_catalog(catalog)
    uri = model_uri or tracking.registered_model_uri(catalog, data_hash, variant)
    try:
        model = tracking.load_scan_model(uri, catalog, trust_model_code)
    except UntrustedModelError:
        raise
    except Exception as exc:  # MLflow raises its own types for a missing model or alias
        if model_uri is None:
            get_run_logger().warning("no registered covariance model to predict with: %s", exc)
            return None
        raise ConfigError(
            f"model URI {model_uri!r} does not load from {catalog.tracking_uri}: {exc}"
        ) from None
    return SequencePredictor(model, lambda seq: catalog.open_sequence(dataset, seq))


def _sequence_inputs(
    spec: RunSpec, sequence: str, predictor: Any | None, seed: int | None = None
) -> tuple[Any, dict[str, Any]]:
    """The sequence's reader and the arguments of evaluation.prepare / evaluate after it, from
    the spec (seed: the configuration's unless given)."""
    catalog, cfg, dataset = spec.catalog(), spec.cfg, spec.dataset
    reader = catalog.open_sequence(dataset, sequence)
    return reader, {
        "localizer": evaluation.make_localizer(reader, cfg),
        "settings": cfg.kalman,
        "store": catalog.store(),
        "config_hash": cfg.result_hash(),
        "engine_name": engine_name(cfg.icp),
        "predictor": predictor,
        "oxts_root": catalog.entry(dataset).get("oxts_root"),
        "seed": cfg.seed if seed is None else seed,
        "regime": cfg.perturbation.regime,
        "map_draws": cfg.local_map.map_draws,
    }


@task(name="evaluate_sequence", task_run_name="kalman {sequence} seed {seed}")
def evaluate_sequence_task(
    sequence: str,
    spec: RunSpec,
    frame_range: tuple[int, int] | None,
    predictor: Any | None = None,
    seed: int | None = None,
) -> evaluation.SequenceEvaluation:
    reader, inputs = _sequence_inputs(spec, sequence, predictor, seed)
    result = evaluation.evaluate(reader, frame_range=frame_range, **inputs)
    get_run_logger().info(
        "sequence %s: %s", sequence, {r.strategy: round(r.ade_m, 5) for r in result.results}
    )
    return result


def evaluation_params(cfg: NeucovConfig, dataset: str, model_uri: str | None) -> dict[str, Any]:
    """The parameters that make an evaluation's numbers, flat (hashed, logged, stored)."""
    return {
        "dataset": dataset,
        "profile": cfg.profile,
        "covariance_config_hash": cfg.result_hash(),
        "engine": engine_name(cfg.icp),
        "local_map": cfg.local_map.model_dump(mode="json"),
        "icp": cfg.icp.model_dump(mode="json"),
        "model_uri": model_uri,
        **{f"kalman.{k}": v for k, v in cfg.kalman.model_dump().items()},
    }


@flow(name="evaluate_kalman", log_prints=True, flow_run_name=run_namer("kalman"))
def evaluate_kalman(
    spec: RunSpec = RunSpec(),
    sequences: list[str] | None = None,
    frame_ranges: dict[str, tuple[int, int]] | None = None,
    model_uri: str | None = None,
    strategies: list[str] | None = None,
    predictor: Any | None = None,
    trust_model_code: bool = False,
) -> list[dict[str, Any]]:
    """Evaluate the covariance strategies in the Kalman filter; returns the kf_results rows.

    The settings are the spec's `kalman` section; `strategies` replaces its list; `predictor`
    is any object with predict(sequence, frames) and wins over `model_uri`.
    """
    logger = get_run_logger()
    spec = spec.resolved()
    if strategies is not None:
        spec = spec.with_config(kalman={"strategies": list(strategies)})
    catalog, cfg, dataset = spec.catalog(), spec.cfg, spec.dataset
    if predictor is None and NEEDS_MODEL & set(cfg.kalman.strategies):
        predictor = _predictor(
            model_uri, catalog, dataset, tracking.model_data_key(cfg),
            tracking.model_variant(cfg), trust_model_code,
        )  # fmt: skip
    params = evaluation_params(cfg, dataset, model_uri)
    config_hash = evaluation.evaluation_hash({**params, "frame_ranges": frame_ranges})
    sequences = sequences or catalog.sequences(dataset)
    seeds = list(cfg.kalman.seeds) or [cfg.seed]
    results = [
        evaluate_sequence_task(seq, spec, (frame_ranges or {}).get(seq), predictor, seed)
        for seq in sequences
        for seed in seeds
    ]  # fmt: skip
    rows, artifacts = write_outputs(
        catalog, results, config_hash, model_uri, params, cfg.perturbation.regime
    )
    table = evaluation.results_table(results, config_hash)
    create_markdown_artifact(markdown=table, key="kalman-evaluation", description="Table 3")
    logger.info("config %s\n%s", config_hash, table)
    try:
        tracking.log_evaluation_run(
            catalog,
            {**params, "config_hash": config_hash},
            rows,
            artifacts,
            run_name=f"kalman-{dataset}-{config_hash}",
            model_uri=getattr(predictor, "model_uri", None),
            cfg=cfg,
        )
    except Exception as exc:  # tracking is a report, not a result: the rows are written
        logger.warning("MLflow logging failed: %s: %s", type(exc).__name__, exc)
    return rows


def write_outputs(
    catalog: Catalog,
    results: list[evaluation.SequenceEvaluation],
    config_hash: str,
    model_uri: str | None,
    params: dict[str, Any],
    regime: str | None = None,
) -> tuple[list[dict[str, Any]], list[Path]]:
    """kf_results rows (one set per sequence, seed and hash, each row with the strategy's summary
    over all runs), plots and the markdown table."""
    root = catalog.table_uri("kf_results")
    reports = catalog.path("reports") / "kalman" / config_hash
    summary = evaluation.run_summary(
        [r for ev in results for r in evaluation.kf_rows(ev, config_hash, model_uri)]
    )
    rows, artifacts = [], []
    several = len({ev.seed for ev in results}) > 1
    for ev in results:
        evaluation.write_kf_results(
            root, ev, config_hash, model_uri, {"params": params}, summary, regime
        )
        rows += [
            {**r, "sequence": ev.sequence}
            for r in evaluation.kf_rows(ev, config_hash, model_uri, summary, regime)
        ]
        artifacts += plots.plot_evaluation(ev, reports / f"seed{ev.seed}" if several else reports)
    table_path = reports / "table3.md"
    table_path.write_text(evaluation.results_table(results, config_hash) + "\n")
    artifacts.append(table_path)
    return rows, artifacts


def tuning_sequences(cfg: NeucovConfig, sequences: list[str] | None) -> list[str]:
    """The sequences to choose the filter's noise on: those given, or the split's validation
    sequences; a ConfigError when there are none or when one is in the test split."""
    from neucov.errors import ConfigError

    chosen = [str(s) for s in (sequences or cfg.split.val_sequences)]
    if not chosen:
        raise ConfigError(
            f"profile {cfg.profile!r} names no validation sequences (split.val_sequences); "
            "name them with --sequence"
        )
    on_test = sorted(set(chosen) & {str(s) for s in cfg.split.test_sequences})
    if on_test:
        raise ConfigError(
            f"sequence(s) {on_test} are in the test split of profile {cfg.profile!r}: the "
            "filter's noise is chosen on validation sequences only"
        )
    return chosen


@task(name="tune_imu_noise", task_run_name="kalman noise grid {sequences}")
def tune_imu_noise_task(
    spec: RunSpec,
    sequences: list[str],
    predictor: Any | None,
    gyro_noise_radps: list[float],
    accel_noise_mps2: list[float],
    select: str,
) -> evaluation.NoiseTuning:
    prepared = []
    for sequence in sequences:
        reader, inputs = _sequence_inputs(spec, sequence, predictor)
        prepared.append(evaluation.prepare(reader, **inputs))
    return evaluation.tune_imu_noise(
        prepared, spec.cfg.kalman, gyro_noise_radps, accel_noise_mps2, select
    )


@flow(name="tune_kalman", log_prints=True, flow_run_name=run_namer("kalman-noise"))
def tune_kalman(
    spec: RunSpec = RunSpec(),
    gyro_noise_radps: list[float] = [0.003, 0.01, 0.03, 0.1],  # noqa: B006 (Prefect parameters)
    accel_noise_mps2: list[float] = [0.03, 0.1, 0.3, 1.0, 3.0],  # noqa: B006
    select: str = "fixed",
    sequences: list[str] | None = None,
    model_uri: str | None = None,
    trust_model_code: bool = False,
) -> dict[str, Any]:
    """Choose the filter's IMU noise on the sequences given (default: the split's validation
    sequences; training ones may be named too); a test sequence is refused. Writes the grid
    under reports/kalman_noise/ and logs it to MLflow; returns the markdown, the chosen values
    and their overrides."""
    import json
    from dataclasses import asdict

    logger = get_run_logger()
    spec = spec.resolved()
    catalog, cfg, dataset = spec.catalog(), spec.cfg, spec.dataset
    sequences = tuning_sequences(cfg, sequences)
    predictor = None
    if NEEDS_MODEL & set(cfg.kalman.strategies):
        predictor = _predictor(
            model_uri, catalog, dataset, tracking.model_data_key(cfg),
            tracking.model_variant(cfg), trust_model_code,
        )  # fmt: skip
    result = tune_imu_noise_task(
        spec, sequences, predictor, list(gyro_noise_radps), list(accel_noise_mps2), select
    )
    params = {
        **evaluation_params(cfg, dataset, model_uri),
        "tuning.sequences": sequences,
        "tuning.select": select,
        "tuning.gyro_noise_radps": list(gyro_noise_radps),
        "tuning.accel_noise_mps2": list(accel_noise_mps2),
    }
    key = evaluation.evaluation_hash(params)
    reports = catalog.path("reports") / "kalman_noise" / key
    reports.mkdir(parents=True, exist_ok=True)
    markdown = result.markdown()
    (reports / "grid.md").write_text(markdown + "\n")
    (reports / "grid.json").write_text(
        json.dumps(
            {
                "params": params,
                "best": {
                    "gyro_noise_radps": result.best.gyro_noise_radps,
                    "accel_noise_mps2": result.best.accel_noise_mps2,
                },
                "points": [asdict(p) for p in result.points],
            },
            indent=1,
            default=str,
        )
    )
    create_markdown_artifact(markdown=markdown, key="kalman-noise", description="IMU noise grid")
    logger.info("IMU noise grid %s\n%s", key, markdown)
    try:
        tracking.log_tuning_run(
            catalog, params, result, [reports / "grid.md", reports / "grid.json"], key, cfg
        )
    except Exception as exc:  # tracking is a report, not a result: the files are written
        logger.warning("MLflow logging failed: %s: %s", type(exc).__name__, exc)
    return {
        "markdown": markdown,
        "gyro_noise_radps": result.best.gyro_noise_radps,
        "accel_noise_mps2": result.best.accel_noise_mps2,
        "overrides": result.overrides(),
        "report": str(reports / "grid.md"),
    }
