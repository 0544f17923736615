"""The `neucov` command line. Library errors become a red message and exit code 2 here only.

Every command reads datasets and parameters through the data catalog (--catalog, --data-root,
--profile, --set section.key=value).
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from neucov.errors import NeucovError
from neucov.flows.spec import RunSpec

app = typer.Typer(
    no_args_is_help=True,
    help="neucov: Monte Carlo ICP covariance datasets, learned covariances, Kalman evaluation.",
    pretty_exceptions_enable=False,
)
schedule_app = typer.Typer(no_args_is_help=True, help="Serve flows as scheduled deployments.")
app.add_typer(schedule_app, name="schedule")
# soft_wrap: messages are never hard-wrapped (paths and values stay whole, greppable).
console = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)


class _State:
    catalog_path: Path | None = None
    data_root: Path | None = None


state = _State()

ProfileOpt = Annotated[
    str, typer.Option("--profile", "-p", help="Parameter profile of the catalog.")
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a parameter, e.g. --set perturbation.n_trials=50."),
]


def _catalog():
    from neucov.flows.catalog import Catalog

    return Catalog.load(state.catalog_path, state.data_root)


def _config(profile: str, overrides: list[str] | None):
    from neucov.config import parse_overrides

    return _catalog().config(profile, parse_overrides(overrides or []))


def handle_errors(fn):
    """Turn neucov's own errors into a clear message and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except NeucovError as exc:
            console.print(f"[bold red]error:[/] {exc}", highlight=False, markup=True)
            raise typer.Exit(2) from None

    return wrapper


def _version_callback(value: bool) -> None:
    if not value:
        return
    import importlib

    import neucov

    out.print(f"neucov {neucov.__version__} (Python {sys.version.split()[0]})")
    ok = True
    for mod in ("open3d", "torch", "duckdb", "pyarrow", "prefect", "mlflow"):
        try:
            m = importlib.import_module(mod)
            extra = ""
            if mod == "torch":
                extra = f" (CUDA {'available' if m.cuda.is_available() else 'not available'})"
            out.print(f"  {mod} {getattr(m, '__version__', '?')}{extra}")
        except Exception as exc:  # report every broken dependency, not only the first
            ok = False
            out.print(f"  [red]{mod}: cannot import ({type(exc).__name__}: {exc})[/]")
    raise typer.Exit(0 if ok else 1)


@app.callback()
def main(
    catalog: Annotated[
        Path | None, typer.Option("--catalog", help="data_catalog.yaml to use.")
    ] = None,
    data_root: Annotated[
        Path | None, typer.Option("--data-root", help="Root of ${data_root} in the catalog.")
    ] = None,
    log_level: Annotated[
        str,
        typer.Option(
            "--log-level", help="Level of neucov's log lines on the console: DEBUG, INFO, WARNING."
        ),
    ] = "INFO",
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_version_callback,
            is_eager=True,
            help="Print versions and check that Open3D, torch and duckdb import.",
        ),
    ] = False,
) -> None:
    import logging

    if not isinstance(logging.getLevelName(log_level.upper()), int):
        raise typer.BadParameter(
            f"{log_level!r}: expected DEBUG, INFO, WARNING or ERROR", param_hint="--log-level"
        )
    from neucov.flows.runtime import configure_logging, quiet_defaults

    quiet_defaults(log_level)  # before anything imports Prefect: it reads these at import
    configure_logging(log_level)
    state.catalog_path = catalog
    state.data_root = data_root


def _prefect():
    """The Prefect API for a command that runs flows: $PREFECT_API_URL, or one temporary server
    for the whole command, shared by its worker processes, gone when the command ends or dies."""
    from neucov.flows.runtime import temporary_server

    return temporary_server()


# -- doctor and config -------------------------------------------------------------------------

config_app = typer.Typer(no_args_is_help=True, help="The resolved configuration.")
app.add_typer(config_app, name="config")


@config_app.command("show")
@handle_errors
def config_show(profile: ProfileOpt = "demo", overrides: SetOpt = None) -> None:
    """The profile with its overrides, as every stage sees it, and its hashes."""
    import yaml

    from neucov.flows.tracking import config_hash

    cfg = _config(profile, overrides)
    sys.stdout.write(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    sys.stdout.write(
        f"# result hash (the covariance rows' config_hash): {cfg.result_hash()}\n"
        f"# config hash (every section, as logged with a run): {config_hash(cfg)}\n"
    )


@app.command()
@handle_errors
def doctor() -> None:
    """Check what a run needs: libusb, Open3D, the compiler and fast kernel, the Prefect API,
    the tracking URI and the data paths. One line per check; exit 1 when one fails."""
    from neucov.flows.doctor import run_checks

    results = run_checks(_catalog())
    colour = {"ok": "green", "warn": "yellow", "fail": "red"}
    for c in results:
        out.print(f"[{colour[c.status]}]{c.status:4}[/] {c.name}: {c.detail}", highlight=False)
    if any(c.status == "fail" for c in results):
        raise typer.Exit(1)


# -- simulate ---------------------------------------------------------------------------------


@app.command()
@handle_errors
def simulate(
    sequence: Annotated[str, typer.Option(help="Sequence name to write.")] = "00",
    dataset: Annotated[str, typer.Option(help="Catalog dataset to write into.")] = "sim",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
) -> None:
    """Simulate a drive with the built-in HDL-64E simulator, in the KITTI odometry layout."""
    from rich.progress import Progress

    from neucov.sim import simulate_sequence

    cfg = _config(profile, overrides)
    root = _catalog().path(dataset)
    with Progress(console=console) as progress:
        task = progress.add_task(f"simulating sequence {sequence}", total=cfg.sim.n_scans)

        def tick(done: int, total: int) -> None:
            progress.update(task, completed=done, total=total)

        result = simulate_sequence(root, sequence, cfg.sim, progress=tick)
    segs = ", ".join(f"{k}: {len(v)}" for k, v in result.segments.items())
    out.print(
        f"wrote {result.n_scans} scans to {root}/sequences/{sequence} "
        f"in {result.seconds:.1f} s ({segs})"
    )


# -- info -------------------------------------------------------------------------------------


@app.command()
@handle_errors
def info(
    name: Annotated[str | None, typer.Argument(help="A catalog dataset or table name.")] = None,
    sequence: Annotated[str | None, typer.Option(help="Sequence of a sequence dataset.")] = None,
    dataset: Annotated[
        str | None,
        typer.Option(
            help="For the covariances table: list rows whose inputs in this dataset "
            "changed since they were written (stale)."
        ),
    ] = None,
) -> None:
    """What the catalog names, what a sequence holds, or what a table holds."""
    import numpy as np
    from rich.table import Table

    from neucov.errors import DataError

    catalog = _catalog()
    if name is None:
        table = Table("name", "type", "location", "description", title=str(catalog.file))
        for entry in catalog.entries.values():
            loc = entry.get("path") or entry.get("uri") or entry.get("name") or ""
            table.add_row(entry.name, entry.type, str(loc), entry.description[:70])
        out.print(table)
        out.print(f"profiles: {', '.join(catalog.profiles)}")
        return
    entry = catalog.entry(name)
    if entry.type == "kitti_odometry":
        sequences = catalog.require_sequences(name, [sequence] if sequence else None)
        table = Table("sequence", "poses", "scans", "labels", "imu", "duration s", title=name)
        for seq in sequences:
            reader = catalog.open_sequence(name, seq)
            frames = list(reader.frames)
            scans = [f for f in frames if reader.has_scan(f)]
            labels = bool(scans) and reader.labels(scans[0]) is not None
            imu = reader.imu()
            times = reader.times_s[np.isfinite(reader.times_s)]  # KITTI: times of scans only
            table.add_row(
                seq,
                str(len(frames)),
                str(len(scans)),
                "yes" if labels else "no",
                imu.source if imu is not None else "none",
                f"{times.max() - times.min():.1f}" if len(times) else "-",
            )
        out.print(table)
    elif entry.type == "delta_table":
        from neucov import tables
        from neucov.sql import connection_errors, open_read_only, table_summary

        con = open_read_only(catalog.tables())
        if name in connection_errors(con):
            raise DataError(connection_errors(con)[name])
        result = table_summary(con, name, catalog.table_uri(name))
        _print_arrow(result, title=f"{name} (version {tables.version(catalog.table_uri(name))})")
        if name == "covariances" and dataset:
            from neucov.generation import job as gen

            readers = {s: catalog.open_sequence(dataset, s) for s in catalog.sequences(dataset)}
            stale = gen.stale_rows(readers, {n: catalog.table_uri(n) for n in gen.TABLES})
            out.print(f"stale rows (inputs changed since they were written): {len(stale)}")
            for row in stale[:50]:
                out.print(f"  {row['sequence']}:{row['frame']} config {row['config_hash']}")
    else:
        out.print(entry)


# -- generate ---------------------------------------------------------------------------------

SequenceOpt = Annotated[
    list[str] | None, typer.Option("--sequence", "-s", help="Sequence(s); default: all.")
]
FramesOpt = Annotated[
    str | None, typer.Option("--frames", help="Inclusive frame range FIRST:LAST (one sequence).")
]


def _frame_ranges(sequences: list[str] | None, frames: str | None) -> dict | None:
    from neucov.errors import ConfigError

    if frames is None:
        return None
    if not sequences or len(sequences) != 1:
        raise ConfigError("--frames needs exactly one --sequence")
    try:
        first, last = (int(x) for x in frames.split(":"))
    except ValueError:
        raise ConfigError(f"--frames {frames!r}: expected FIRST:LAST, e.g. 20:30") from None
    if first < 0 or last < first:
        raise ConfigError(f"--frames {frames}: FIRST must be >= 0 and <= LAST (inclusive range)")
    return {sequences[0]: (first, last)}


def _run_with_table_progress(fn, roots: dict, sequences: list[str], total: int, label: str):
    """Run fn() in a thread and show progress from the rows that appear in the tables (works for
    every task runner, Dask workers on other machines included)."""
    import contextvars
    import threading

    from rich.progress import BarColumn, Progress, TimeElapsedColumn

    from neucov.generation import job as gen

    result: dict = {}

    def target() -> None:
        try:
            result["value"] = fn()
        except BaseException as exc:  # re-raised in the calling thread
            result["error"] = exc

    def count() -> int:
        return gen.rows_written(roots, sequences)

    start = count()
    # The flow's thread sees this thread's Prefect settings (the command's API URL).
    thread = threading.Thread(target=contextvars.copy_context().run, args=(target,), daemon=True)
    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        "{task.completed}/{task.total}",
        TimeElapsedColumn(),
        console=console,
    ) as progress:
        task = progress.add_task(label, total=total)
        thread.start()
        while thread.is_alive():
            thread.join(2.0)
            progress.update(task, completed=min(count() - start, total))
        progress.update(task, completed=min(count() - start, total))
    if "error" in result:
        raise result["error"]
    return result["value"]


@app.command()
@handle_errors
def generate(
    dataset: Annotated[str, typer.Option(help="Catalog sequence dataset.")] = "sim",
    sequence: SequenceOpt = None,
    frames: FramesOpt = None,
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    retry_failed: Annotated[
        bool, typer.Option("--retry-failed", help="Re-run the frames of the failures table.")
    ] = False,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run", help="Print shards, frames already done and an ETA; run nothing."
        ),
    ] = False,
) -> None:
    """Generate the covariance dataset (Prefect flow `generate_covariances`)."""
    from neucov.generation import job as gen

    catalog = _catalog()
    cfg = _config(profile, overrides)
    sequences = catalog.require_sequences(dataset, sequence)
    ranges = _frame_ranges(sequence, frames)
    readers = {seq: catalog.open_sequence(dataset, seq) for seq in catalog.sequences(dataset)}
    shards, _ = gen.plan(readers, cfg, sequences, ranges)
    total = sum(len(s.frames) for s in shards)
    roots = {name: catalog.table_uri(name) for name in gen.TABLES}
    if dry_run:
        _print_markdown(gen.dry_run(shards, cfg, roots, retry_failed).markdown())
        return
    with _prefect():
        from neucov.flows.generate import generate_covariances

        spec = _spec(profile, overrides, dataset, check_tracking=False, config=cfg)
        summary = _run_with_table_progress(
            lambda: generate_covariances(
                spec=spec, sequences=sequences, frame_ranges=ranges, retry_failed=retry_failed
            ),
            roots,
            sequences,
            total,
            f"covariances {dataset}:{','.join(sequences)}",
        )
    _print_markdown(summary["markdown"])


@schedule_app.command("generate")
@handle_errors
def schedule_generate(
    cron: Annotated[str, typer.Option(help='Cron schedule, e.g. "0 2 * * *".')],
    dataset: Annotated[str, typer.Option(help="Catalog sequence dataset.")] = "sim",
    sequence: SequenceOpt = None,
    frames: FramesOpt = None,
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    name: Annotated[str, typer.Option(help="Deployment name.")] = "generate-covariances",
    downstream: Annotated[
        bool,
        typer.Option(
            "--downstream/--no-downstream",
            help="Also serve training and the Kalman evaluation, each triggered when the stage "
            "before it completes.",
        ),
    ] = False,
) -> None:
    """Serve `generate_covariances` as a scheduled deployment (needs `prefect server start` and
    PREFECT_API_URL; the temporary server of a single run cannot schedule).

    Every deployment has a concurrency limit of 1 with the CANCEL_NEW strategy: a run that
    would start while the previous one still holds the slot (a nightly cron on a job of many
    hours) is cancelled instead of stacking on the same shards."""
    import os

    from neucov.errors import ConfigError
    from neucov.flows.deployments import serve_deployments

    if not os.environ.get("PREFECT_API_URL"):
        raise ConfigError(
            "scheduling needs a running Prefect server: start `prefect server start` and set "
            "PREFECT_API_URL=http://127.0.0.1:4200/api"
        )
    # Not resolved: every scheduled run reads the catalog's profile as it is when it starts.
    spec = _spec(profile, overrides, dataset, check_tracking=False, resolve=False)
    common = {"spec": spec.model_dump(mode="json", exclude={"config"})}
    generation = {
        "sequences": sequence,
        "frame_ranges": _frame_ranges(sequence, frames),
        **common,
    }
    out.print(
        f"serving deployment generate_covariances/{name} on cron {cron!r}"
        + (" with training and evaluation downstream" if downstream else "")
        + " (Ctrl-C stops)"
    )
    serve_deployments(name, cron, generation, common if downstream else None, dataset)


# -- learning and evaluation ------------------------------------------------------------------


def _spec(
    profile: str,
    overrides: list[str] | None,
    dataset: str = "sim",
    check_tracking: bool = True,
    config=None,
    resolve: bool = True,
) -> RunSpec:
    """The run spec of a command, resolved here once (every flow it starts uses it as it is;
    ``config`` when the command resolved it already). The tracking server is checked first for
    the commands that log to MLflow, so a dead one is a clear error in seconds."""
    from neucov.config import parse_overrides
    from neucov.flows.runtime import check_tracking_server

    catalog = _catalog()
    if check_tracking:
        check_tracking_server(catalog.tracking_uri)
    spec = RunSpec(
        catalog_file=str(catalog.file),
        data_root=str(state.data_root) if state.data_root else None,
        dataset=dataset,
        profile=profile,
        overrides=parse_overrides(overrides or []),
        config=config,
    )
    return spec.resolved() if resolve else spec


DatasetOpt = Annotated[str, typer.Option(help="Catalog sequence dataset.")]
TrustOpt = Annotated[
    bool,
    typer.Option(
        "--trust-model-code",
        help="Let an MLflow model run the code it ships when it loads (default: neucov reads "
        "only its model.json and weights.pt and refuses a folder that needs its code).",
    ),
]


@app.command()
@handle_errors
def pretrain(
    dataset: DatasetOpt = "sim", profile: ProfileOpt = "demo", overrides: SetOpt = None
) -> None:
    """Segmentation pre-training of the Cylinder3D backbone on SemanticKITTI labels."""

    spec = _spec(profile, overrides, dataset)
    with _prefect():
        from neucov.flows.train import pretrain_segmentation_flow

        result = pretrain_segmentation_flow(spec=spec)
    out.print(f"backbone weights: {result['weights']}\nmodel URI: {result['model_uri']}")


@app.command()
@handle_errors
def train(
    dataset: DatasetOpt = "sim",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    init_from: Annotated[
        str | None,
        typer.Option(
            "--init-from", help="Backbone weights: an MLflow model URI or a checkpoint path."
        ),
    ] = None,
    run_name: Annotated[str | None, typer.Option(help="MLflow run name.")] = None,
    resume: Annotated[bool, typer.Option(help="Resume from the last checkpoint.")] = True,
    table_version: Annotated[
        int | None,
        typer.Option(
            "--table-version",
            help="Train on the covariances table as it was at this version (default: newest).",
        ),
    ] = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """Train the covariance model (flow `train_covariance_model`), log it to MLflow."""

    if init_from:
        from neucov.flows.tracking import check_model_source

        check_model_source(init_from, _catalog(), trust_model_code)  # before any work starts
        overrides = [*(overrides or []), f"train.init_from={init_from}"]
    if table_version is not None:
        overrides = [*(overrides or []), f"train.table_version={table_version}"]
    spec = _spec(profile, overrides, dataset)
    with _prefect():
        from neucov.flows.train import train_covariance_model

        result = train_covariance_model(
            spec=spec, run_name=run_name, resume=resume, trust_model_code=trust_model_code
        )
    out.print(
        f"model {result['model_uri']} (version {result['version']}, champion: "
        f"{result['champion']}), best val KL {result['best_val_kl']:.4g}, "
        f"test KL {result['test_kl']:.4g}"
    )


@app.command("learning-curve")
@handle_errors
def learning_curve_command(
    dataset: DatasetOpt = "sim",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    sizes: Annotated[
        str | None,
        typer.Option(help="Comma-separated training-set sizes (default: n/8, n/4, n/2, n)."),
    ] = None,
    seeds: Annotated[str, typer.Option(help="Comma-separated seeds, one run each.")] = "0",
) -> None:
    """Test KL against the number of training scans (flow `learning_curve`), in MLflow."""
    spec = _spec(profile, overrides, dataset)
    with _prefect():
        from neucov.flows.train import learning_curve_flow

        result = learning_curve_flow(
            spec=spec,
            sizes=[int(v) for v in sizes.split(",")] if sizes else None,
            seeds=[int(v) for v in seeds.split(",")],
        )
    out.print(result["markdown"])
    out.print(f"plot: {result['plot']}")


@app.command("evaluate-model")
@handle_errors
def evaluate_model_command(
    dataset: DatasetOpt = "sim",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    model: Annotated[
        list[str] | None,
        typer.Option(help="NAME=MODEL_URI to evaluate (default: the trained variants)."),
    ] = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """KL and MAE on the test split (the paper's Table 2) next to the baselines."""
    from neucov.errors import ConfigError

    uris = None
    if model:
        try:
            uris = dict(m.split("=", 1) for m in model)
        except ValueError:
            raise ConfigError(f"--model {model}: expected NAME=MODEL_URI") from None
        from neucov.flows.tracking import check_model_source

        for uri in uris.values():  # before any work starts
            check_model_source(uri, _catalog(), trust_model_code)
    spec = _spec(profile, overrides, dataset)
    with _prefect():
        from neucov.flows.train import evaluate_covariance_model

        result = evaluate_covariance_model(
            spec=spec, model_uris=uris, trust_model_code=trust_model_code
        )
    _print_markdown(result["markdown"])


@app.command("evaluate-kalman")
@handle_errors
def evaluate_kalman_command(
    dataset: DatasetOpt = "sim",
    sequence: SequenceOpt = None,
    frames: FramesOpt = None,
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    model_uri: Annotated[
        str | None,
        typer.Option(help="Model for the predicted strategy (default: the registered champion)."),
    ] = None,
    strategies: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated: fixed, fixed_predicted, predicted, oracle, hessian, censi, "
            "hessian_icp, censi_icp (closed forms at the ICP result)."
        ),
    ] = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """Kalman filter with IMU motion model and ICP corrections: ADE/FDE/NEES per strategy."""
    from neucov.evaluation import table_markdown

    sequence = _catalog().require_sequences(dataset, sequence) if sequence else None
    ranges = _frame_ranges(sequence, frames)
    if model_uri:
        from neucov.flows.tracking import check_model_source

        check_model_source(model_uri, _catalog(), trust_model_code)  # before any work starts
    spec = _spec(profile, overrides, dataset)
    with _prefect():
        from neucov.flows.evaluate import evaluate_kalman

        rows = evaluate_kalman(
            spec=spec,
            sequences=sequence,
            frame_ranges=ranges,
            model_uri=model_uri,
            strategies=strategies.split(",") if strategies else None,
            trust_model_code=trust_model_code,
        )
    _print_markdown(table_markdown([r for r in rows if r.get("skipped_reason") is None]))
    for r in rows:
        if r.get("skipped_reason"):
            out.print(f"- {r['sequence']} {r['strategy']}: skipped, {r['skipped_reason']}")


@app.command("tune-kalman")
@handle_errors
def tune_kalman_command(
    dataset: DatasetOpt = "sim",
    sequence: Annotated[
        list[str] | None,
        typer.Option(
            "--sequence",
            "-s",
            help="Sequence(s) to choose on (any but the test split's); default: the split's "
            "validation sequences.",
        ),
    ] = None,
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    gyro: Annotated[
        str, typer.Option(help="Comma-separated gyro noise values, rad/s per record.")
    ] = "0.003,0.01,0.03,0.1",
    accel: Annotated[
        str, typer.Option(help="Comma-separated accelerometer noise values, m/s^2 per record.")
    ] = "0.03,0.1,0.3,1,3",
    select: Annotated[
        str, typer.Option(help="Strategy whose mean ADE over the sequences chooses.")
    ] = "fixed",
    model_uri: Annotated[
        str | None,
        typer.Option(help="Model for the predicted strategy (default: the registered champion)."),
    ] = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """Choose the filter's IMU noise on validation sequences (flow `tune_kalman`): a grid of
    gyro x accel values on one ICP chain per sequence; test sequences are refused."""
    from neucov.errors import ConfigError

    sequence = _catalog().require_sequences(dataset, sequence) if sequence else None
    try:
        gyros, accels = [float(v) for v in gyro.split(",")], [float(v) for v in accel.split(",")]
    except ValueError:
        raise ConfigError(f"--gyro {gyro!r} / --accel {accel!r}: expected numbers") from None
    if model_uri:
        from neucov.flows.tracking import check_model_source

        check_model_source(model_uri, _catalog(), trust_model_code)  # before any work starts
    spec = _spec(profile, overrides, dataset)
    with _prefect():
        from neucov.flows.evaluate import tune_kalman

        result = tune_kalman(
            spec=spec,
            gyro_noise_radps=gyros,
            accel_noise_mps2=accels,
            select=select,
            sequences=sequence,
            model_uri=model_uri,
            trust_model_code=trust_model_code,
        )
    _print_markdown(result["markdown"])
    out.print("use: " + " ".join(f"--set {o}" for o in result["overrides"]))
    out.print(f"report: {result['report']}")


def _pose_option(text: str) -> list[float]:
    from neucov.errors import ConfigError

    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise ConfigError(f"--init-pose {text!r}: expected numbers") from None
    if len(values) not in (12, 16):
        raise ConfigError(
            f"--init-pose: {len(values)} numbers; expected 12 or 16 (row-major T_world_scan)"
        )
    return values + ([0.0, 0.0, 0.0, 1.0] if len(values) == 12 else [])


@app.command()
@handle_errors
def predict(
    scan: Annotated[Path, typer.Argument(help="The scan: a KITTI .bin, or .npy of (N, 3|4).")],
    map_source: Annotated[
        str,
        typer.Option(
            "--map",
            help="The prior map: DATASET:SEQUENCE:FRAME (the local map generation builds from "
            "that frame's neighbours) or a point cloud file Open3D reads (.pcd, .ply).",
        ),
    ],
    init_pose: Annotated[
        str | None,
        typer.Option(
            help="Where ICP starts: 12 or 16 numbers, row-major T_world_scan (default: the "
            "frame's pose for a dataset map, the identity for a map file).",
        ),
    ] = None,
    model_uri: Annotated[
        str | None, typer.Option(help="Covariance model (models:/..., runs:/..., a folder).")
    ] = None,
    fmt: Annotated[str, typer.Option("--format", help="table or json.")] = "table",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """Pose, closed-form covariances and the model's covariance of one scan against a map."""
    import json

    import numpy as np

    from neucov.errors import ConfigError
    from neucov.generation.localmap import LocalMapConfig
    from neucov.icp.engine import IcpConfig
    from neucov.predict import (
        predict_covariance,
        prior_map_from_dataset,
        prior_map_from_points,
        read_point_cloud,
    )

    if fmt not in ("table", "json"):
        raise ConfigError(f"--format {fmt!r}: expected table or json")
    catalog = _catalog()
    cfg = _config(profile, overrides)
    model = None
    icp, local_map = cfg.icp, cfg.local_map
    if model_uri:
        from neucov.flows import tracking

        tracking.use_catalog(catalog)
        model = tracking.load_scan_model(model_uri, catalog, trust_model_code)
        recorded = model.settings or {}
        if "icp" in recorded and not overrides:  # the settings its closed form was trained on
            icp = IcpConfig(**recorded["icp"])
            local_map = LocalMapConfig(**recorded["local_map"])
    points = read_point_cloud(scan)
    T_init = None if init_pose is None else np.asarray(_pose_option(init_pose)).reshape(4, 4)
    if Path(map_source).is_file():
        prior = prior_map_from_points(read_point_cloud(map_source), local_map, map_source)
        T_init = np.eye(4) if T_init is None else T_init
    else:
        parts = map_source.split(":")
        if len(parts) != 3 or not parts[2].isdigit():
            raise ConfigError(f"--map {map_source!r}: not a file, and not DATASET:SEQUENCE:FRAME")
        dataset, sequence, frame = parts[0], parts[1], int(parts[2])
        reader = catalog.open_sequence(dataset, sequence)
        prior = prior_map_from_dataset(reader, frame, local_map, cfg.seed)
        T_init = reader.pose(frame) if T_init is None else T_init
    result = predict_covariance(points, prior, T_init, model, icp, local_map)
    if fmt == "json":
        payload = {
            "scan": str(scan),
            "map": prior.source,
            "T_world_scan": result.T_world_scan.tolist(),
            "T_world_scan_init": result.T_world_scan_init.tolist(),
            "fitness": result.fitness,
            "inlier_rmse_m": result.inlier_rmse,
            "iterations": result.iterations,
            "cov_hessian": result.cov_hessian.tolist(),
            "cov_censi": result.cov_censi.tolist(),
            "cov_model": None if result.cov_model is None else result.cov_model.tolist(),
            "model_uri": result.model_uri,
            "variant": result.variant,
            "twist_order": "[u; omega] = (x, y, z, roll, pitch, yaw), scan frame, m^2 / rad^2",
        }
        out.print_json(json.dumps(payload))
        return
    np.set_printoptions(precision=6, suppress=False, linewidth=120)
    say = functools.partial(out.print, markup=False, highlight=False)  # [u; omega] is text
    say(f"scan {scan}: {result.n_scan_points} points after reduction")
    say(f"map {prior.source}: {result.n_map_points} points")
    say(
        f"ICP: fitness {result.fitness:.3f}, inlier RMSE {result.inlier_rmse:.4f} m, "
        f"{result.iterations} iterations"
    )
    say(f"T_world_scan:\n{result.T_world_scan}")
    say("covariances of [u; omega] = (x, y, z, roll, pitch, yaw), scan frame [m^2, rad^2]")
    say(f"closed form (Hessian, sigma^2 H^-1):\n{result.cov_hessian}")
    say(f"closed form (Censi):\n{result.cov_censi}")
    if result.cov_model is None:
        say("model: none given (--model-uri): no learned covariance")
    else:
        say(f"model {result.model_uri} ({result.variant}):\n{result.cov_model}")


@app.command()
@handle_errors
def demo(
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    sequence: Annotated[
        str | None,
        typer.Option(
            help="One sequence to simulate and process (default: the profile's sim.sequences)."
        ),
    ] = None,
) -> None:
    """The whole pipeline on the built-in simulator: simulate -> covariances -> train ->
    Table 2 -> Kalman filter (Table 3) -> summary."""

    t0 = time.perf_counter()
    spec = _spec(profile, overrides)
    with _prefect():
        from neucov.flows.pipeline import neucov_pipeline

        result = neucov_pipeline(spec=spec, sequence=sequence)
    _print_markdown(result["markdown"])
    out.print(f"\ndone in {time.perf_counter() - t0:.0f} s")


# -- sql --------------------------------------------------------------------------------------


def _print_arrow(table, title: str | None = None, max_rows: int = 200) -> None:
    from rich.table import Table

    view = Table(*table.column_names, title=title)
    for row in table.slice(0, max_rows).to_pylist():
        view.add_row(*(_fmt(v) for v in row.values()))
    out.print(view)
    if table.num_rows > max_rows:
        out.print(f"... {table.num_rows - max_rows} more rows (use --format csv)")


LIST_HEAD = 4  # a list longer than this shows its first values, an ellipsis, the last and its size


def _fmt(value, digits: int = 6) -> str:
    """One cell of the table format. Lists (a 36-double covariance) are compact: 4 significant
    digits, and beyond LIST_HEAD values `[a, b, c, d, ..., z] (n=36)`; --format csv/json give them
    whole."""
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    if isinstance(value, list):
        items = [_fmt(v, 4) for v in value]
        if len(items) > LIST_HEAD + 1:
            return "[" + ", ".join(items[:LIST_HEAD]) + f", ..., {items[-1]}] (n={len(items)})"
        return "[" + ", ".join(items) + "]"
    return "" if value is None else str(value)


def _print_markdown(text: str) -> None:
    """Markdown as it is, without the console's hard wraps at 80 columns (they break tables)."""
    sys.stdout.write(text.rstrip("\n") + "\n")
    sys.stdout.flush()


@app.command("sql")
@handle_errors
def sql_command(
    query: Annotated[str, typer.Argument(help="One DuckDB SELECT over the table views.")],
    fmt: Annotated[
        str, typer.Option("--format", "-f", help="table, csv, json or parquet.")
    ] = "table",
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Write to a file.")] = None,
    table_version: Annotated[
        list[str] | None,
        typer.Option(
            "--table-version",
            help="Read a table as it was at a version: TABLE=V, or V for covariances.",
        ),
    ] = None,
) -> None:
    """Query covariances, trials, failures, predictions and kf_results with SQL (DuckDB).

    Read-only: one SELECT statement; anything else (COPY, CREATE, INSERT, ATTACH, INSTALL, SET,
    a second statement) is refused before it runs, and the connection reads only the tables."""
    import duckdb

    from neucov import tables
    from neucov.errors import ConfigError, DataError
    from neucov.sql import check_read_only, connection_errors, open_read_only

    if fmt not in ("table", "csv", "json", "parquet"):
        raise ConfigError(f"--format {fmt!r}: expected table, csv, json or parquet")
    if fmt == "parquet" and output is None:
        raise ConfigError("--format parquet needs --output FILE")
    statement = check_read_only(query)
    roots = _catalog().tables()
    versions = _parse_versions(table_version or [], roots)
    con = open_read_only(roots, versions)
    for name, why in connection_errors(con).items():
        console.print(f"[yellow]warning:[/] table {name} left empty: {why}", highlight=False)
    try:
        table = con.sql(statement).to_arrow_table()
    except duckdb.Error as exc:
        damaged = {n: tables.damaged_files(r) for n, r in roots.items()}
        damaged = {n: f for n, f in damaged.items() if f}
        if damaged:
            raise DataError(
                f"damaged data file(s): {damaged}; the query failed with: {exc}"
            ) from None
        raise ConfigError(f"SQL error: {exc}") from None
    if fmt == "table":
        _print_arrow(table)
        return
    if fmt == "parquet":
        import pyarrow.parquet as pq

        pq.write_table(table, output)
        return
    text = _render_text(table, fmt)
    if output:
        output.write_text(text)
    else:
        sys.stdout.write(text)


def _parse_versions(items: list[str], roots: dict) -> dict[str, int]:
    from neucov.errors import ConfigError

    versions = {}
    for item in items:
        name, _, value = item.rpartition("=")
        name = name or "covariances"
        if name not in roots or not value.isdigit():
            raise ConfigError(
                f"--table-version {item!r}: expected TABLE=VERSION with TABLE one of "
                f"{sorted(roots)}, or a version number for covariances"
            )
        versions[name] = int(value)
    return versions


def _render_text(table, fmt: str) -> str:
    import csv
    import io
    import json

    rows = table.to_pylist()
    if fmt == "json":
        return json.dumps(rows, default=str) + "\n"
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(table.column_names)
    writer.writerows(list(r.values()) for r in rows)
    return buf.getvalue()


if __name__ == "__main__":  # pragma: no cover
    app()
