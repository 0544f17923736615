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

app = typer.Typer(
    no_args_is_help=True,
    help="neucov: Monte Carlo ICP covariance datasets, learned covariances, Kalman evaluation.",
    pretty_exceptions_enable=False,
)
schedule_app = typer.Typer(no_args_is_help=True, help="Serve flows as scheduled deployments.")
app.add_typer(schedule_app, name="schedule")
console = Console(stderr=True)
out = Console()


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
    from neucov.catalog import Catalog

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
    state.catalog_path = catalog
    state.data_root = data_root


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

        result = simulate_sequence(root, sequence, progress=tick, **cfg.sim_kwargs())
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
) -> None:
    """What the catalog names, what a sequence holds, or what a table holds."""
    import numpy as np
    from rich.table import Table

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
        sequences = [sequence] if sequence else catalog.sequences(name)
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
    elif entry.type == "parquet_table":
        from neucov.sql import catalog_tables, connect

        con = connect(catalog_tables(catalog))
        extra = ", count(DISTINCT config_hash) AS config_hashes" if name != "predictions" else ""
        _print_arrow(
            con.sql(
                f"SELECT sequence, count(*) AS rows{extra} FROM {name} GROUP BY sequence ORDER BY 1"
            ).to_arrow_table(),
            title=name,
        )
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
    return {sequences[0]: (first, last)}


def _run_with_table_progress(fn, roots: dict, sequences: list[str], total: int, label: str):
    """Run fn() in a thread and show progress from the rows that appear in the tables (works for
    every task runner, Dask workers on other machines included)."""
    import threading

    from rich.progress import BarColumn, Progress, TimeElapsedColumn

    from neucov import tables

    result: dict = {}

    def target() -> None:
        try:
            result["value"] = fn()
        except BaseException as exc:  # re-raised in the calling thread
            result["error"] = exc

    def count() -> int:
        n = 0
        for name in ("covariances", "failures"):
            for seq in sequences:
                t = tables.read_rows(roots[name], seq, ["frame"])
                n += 0 if t is None else t.num_rows
        return n

    start = count()
    thread = threading.Thread(target=target, daemon=True)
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
) -> None:
    """Generate the covariance dataset (Prefect flow `generate_covariances`)."""
    from flows.generate import generate_covariances
    from neucov import generate as gen
    from neucov.config import parse_overrides

    catalog = _catalog()
    cfg = _config(profile, overrides)
    sequences = sequence or catalog.sequences(dataset)
    ranges = _frame_ranges(sequence, frames)
    total = 0
    for seq in sequences:
        cands = gen.candidate_frames(
            catalog.open_sequence(dataset, seq),
            (ranges or {}).get(seq),
            cfg.local_map.n_prev,
            cfg.local_map.n_next,
            cfg.local_map.edge_policy,
        )
        total += len(cands)
    total = min(total, cfg.split.n_train + cfg.split.n_val + cfg.split.n_test)
    roots = {name: catalog.path(name) for name in gen.TABLES}
    summary = _run_with_table_progress(
        lambda: generate_covariances(
            dataset=dataset,
            sequences=sequences,
            frame_ranges=ranges,
            profile=profile,
            overrides=parse_overrides(overrides or []),
            catalog_file=str(catalog.file),
            data_root=str(state.data_root) if state.data_root else None,
        ),
        roots,
        sequences,
        total,
        f"covariances {dataset}:{','.join(sequences)}",
    )
    out.print(summary["markdown"])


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
) -> None:
    """Serve `generate_covariances` as a scheduled deployment (needs `prefect server start` and
    PREFECT_API_URL; the temporary server of a single run cannot schedule)."""
    import os

    from flows.generate import generate_covariances
    from neucov.config import parse_overrides
    from neucov.errors import ConfigError

    if not os.environ.get("PREFECT_API_URL"):
        raise ConfigError(
            "scheduling needs a running Prefect server: start `prefect server start` and set "
            "PREFECT_API_URL=http://127.0.0.1:4200/api"
        )
    catalog = _catalog()
    params = {
        "dataset": dataset,
        "sequences": sequence,
        "frame_ranges": _frame_ranges(sequence, frames),
        "profile": profile,
        "overrides": parse_overrides(overrides or []),
        "catalog_file": str(catalog.file),
        "data_root": str(state.data_root) if state.data_root else None,
    }
    out.print(f"serving deployment generate_covariances/{name} on cron {cron!r} (Ctrl-C stops)")
    generate_covariances.serve(name=name, cron=cron, parameters=params)


# -- learning and evaluation ------------------------------------------------------------------


def _flow_kwargs(profile: str, overrides: list[str] | None) -> dict:
    from neucov.config import parse_overrides

    return {
        "profile": profile,
        "overrides": parse_overrides(overrides or []),
        "catalog_file": str(_catalog().file),
        "data_root": str(state.data_root) if state.data_root else None,
    }


DatasetOpt = Annotated[str, typer.Option(help="Catalog sequence dataset.")]


@app.command()
@handle_errors
def pretrain(
    dataset: DatasetOpt = "sim", profile: ProfileOpt = "demo", overrides: SetOpt = None
) -> None:
    """Segmentation pre-training of the Cylinder3D backbone on SemanticKITTI labels."""
    from flows.train import pretrain_segmentation_flow

    result = pretrain_segmentation_flow(dataset=dataset, **_flow_kwargs(profile, overrides))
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
) -> None:
    """Train the covariance model (flow `train_covariance_model`), log it to MLflow."""
    from flows.train import train_covariance_model

    if init_from:
        overrides = [*(overrides or []), f"train.init_from={init_from}"]
    result = train_covariance_model(
        dataset=dataset, run_name=run_name, resume=resume, **_flow_kwargs(profile, overrides)
    )
    out.print(
        f"model {result['model_uri']} (version {result['version']}, champion: "
        f"{result['champion']}), best val KL {result['best_val_kl']:.4g}, "
        f"test KL {result['test_kl']:.4g}"
    )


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
) -> None:
    """KL and MAE on the test split (the paper's Table 2) next to the baselines."""
    from flows.train import evaluate_covariance_model
    from neucov.errors import ConfigError

    uris = None
    if model:
        try:
            uris = dict(m.split("=", 1) for m in model)
        except ValueError:
            raise ConfigError(f"--model {model}: expected NAME=MODEL_URI") from None
    result = evaluate_covariance_model(
        dataset=dataset, model_uris=uris, **_flow_kwargs(profile, overrides)
    )
    out.print(result["markdown"])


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
        str | None, typer.Option(help="Comma-separated: fixed,predicted,oracle,hessian,censi.")
    ] = None,
) -> None:
    """Kalman filter with IMU motion model and ICP corrections: ADE/FDE/NEES per strategy."""
    from flows.evaluate import evaluate_kalman
    from neucov.evaluation import table_markdown

    rows = evaluate_kalman(
        dataset=dataset,
        sequences=sequence,
        frame_ranges=_frame_ranges(sequence, frames),
        model_uri=model_uri,
        strategies=strategies.split(",") if strategies else None,
        **_flow_kwargs(profile, overrides),
    )
    out.print(table_markdown([r for r in rows if r.get("skipped_reason") is None]))
    for r in rows:
        if r.get("skipped_reason"):
            out.print(f"- {r['sequence']} {r['strategy']}: skipped, {r['skipped_reason']}")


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
    from flows.pipeline import neucov_pipeline

    t0 = time.perf_counter()
    result = neucov_pipeline(sequence=sequence, **_flow_kwargs(profile, overrides))
    out.print(result["markdown"])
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


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return "" if value is None else str(value)


@app.command("sql")
@handle_errors
def sql_command(
    query: Annotated[str, typer.Argument(help="A DuckDB SELECT over the table views.")],
    fmt: Annotated[
        str, typer.Option("--format", "-f", help="table, csv, json or parquet.")
    ] = "table",
    output: Annotated[Path | None, typer.Option("--output", "-o", help="Write to a file.")] = None,
) -> None:
    """Query covariances, trials, failures, predictions and kf_results with SQL (DuckDB)."""
    import duckdb

    from neucov.errors import ConfigError
    from neucov.sql import catalog_tables, connect

    con = connect(catalog_tables(_catalog()))
    try:
        result = con.sql(query)
    except duckdb.Error as exc:
        raise ConfigError(f"SQL error: {exc}") from None
    if result is None:
        raise ConfigError("the statement returned no rows; `neucov sql` runs queries (SELECT)")
    table = result.to_arrow_table()
    if fmt == "table":
        _print_arrow(table)
        return
    if fmt not in ("csv", "json", "parquet"):
        raise ConfigError(f"--format {fmt!r}: expected table, csv, json or parquet")
    if fmt == "parquet":
        if output is None:
            raise ConfigError("--format parquet needs --output FILE")
        import pyarrow.parquet as pq

        pq.write_table(table, output)
        return
    con.register("_result", table)
    text = _render_text(con, fmt)
    if output:
        output.write_text(text)
    else:
        sys.stdout.write(text)


def _render_text(con, fmt: str) -> str:
    import csv
    import io
    import json

    rows = con.sql("SELECT * FROM _result").fetchall()
    cols = [d[0] for d in con.sql("SELECT * FROM _result").description]
    if fmt == "json":
        return json.dumps([dict(zip(cols, r, strict=True)) for r in rows], default=str) + "\n"
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(cols)
    writer.writerows(rows)
    return buf.getvalue()


if __name__ == "__main__":  # pragma: no cover
    app()
