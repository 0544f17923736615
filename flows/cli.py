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
from rich.markup import escape as rich_escape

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


ModelUriOpt = Annotated[
    str | None,
    typer.Option(
        "--model-uri",
        help="MLflow model URI (models:/NAME/VERSION, models:/NAME@ALIAS, runs:/ID/PATH) for the "
        "predicted strategy; default: the registered champion.",
    ),
]
ModelUrisOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--model-uri",
        help="Model to evaluate, repeatable; NAME=URI names its row (default: the trained "
        "variants).",
    ),
]
TableVersionOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--table-version",
        help="Read a table as it was at a version: TABLE=V (V alone: covariances).",
    ),
]

_URI_SHAPES = {
    "models:/": r"models:/[^/@\s]+(/[^/\s]+|@[^/@\s]+)?",
    "runs:/": r"runs:/[^/\s]+/\S+",
}
_URI_SCHEMES = ("file:", "mlflow-artifacts:", "s3://", "gs://", "http://", "https://", "dbfs:/")


def _model_uri(value: str, option: str = "--model-uri") -> str:
    """`value` when it has the shape of an MLflow model URI (or is an existing path), else a
    ConfigError naming the option: checked before any server starts."""
    import re

    from neucov.errors import ConfigError

    if not value.strip():
        raise ConfigError(
            f"{option} {value!r}: empty; expected a model URI, e.g. models:/NAME@ALIAS"
        )
    for prefix, shape in _URI_SHAPES.items():
        if value.startswith(prefix):
            if re.fullmatch(shape, value):
                return value
            raise ConfigError(
                f"{option} {value!r}: expected {prefix}NAME/VERSION or {prefix}NAME@ALIAS"
                if prefix == "models:/"
                else f"{option} {value!r}: expected runs:/RUN_ID/PATH"
            )
    if value.startswith(_URI_SCHEMES) or Path(value).exists():
        return value
    raise ConfigError(
        f"{option} {value!r}: not a model URI (models:/NAME/VERSION, models:/NAME@ALIAS, "
        "runs:/RUN_ID/PATH) nor an existing path"
    )


def _named_model_uris(items: list[str] | None) -> dict[str, str] | None:
    """--model-uri values, each URI or NAME=URI, as {name: uri} (a URI alone is its own name)."""
    import re

    from neucov.errors import ConfigError

    if not items:
        return None
    uris: dict[str, str] = {}
    for item in items:
        name, sep, uri = item.partition("=")
        if not sep or ":" in name or "/" in name:  # no NAME= part: the URI names itself
            name, uri = item, item
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name) and name != uri:
            raise ConfigError(f"--model-uri {item!r}: NAME must be letters, digits, '_.-'")
        if name in uris:
            raise ConfigError(f"--model-uri {item!r}: the name {name!r} is given twice")
        uris[name] = _model_uri(uri)
    return uris


def _numbers(option: str, text: str, kind: type = int, minimum: float | None = None) -> list:
    """Comma-separated numbers of an option, parsed before any server starts."""
    import math

    from neucov.errors import ConfigError

    try:
        values = [kind(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(
            f"{option} {text!r}: expected comma-separated {kind.__name__}s, e.g. "
            + ("20,40,80" if kind is int else "0.01,0.1")
        ) from None
    bad = [v for v in values if not math.isfinite(v) or (minimum is not None and v < minimum)]
    if bad:
        bound = "finite" if minimum is None else f"finite and at least {minimum}"
        raise ConfigError(f"{option} {text!r}: {bad[0]} is out of range (expected {bound})")
    return values


def _strategies(text: str | None, option: str = "--strategies") -> list[str] | None:
    """Kalman strategy names, each one the filter knows (did you mean ...), or None."""
    import difflib
    from typing import get_args

    from neucov.errors import ConfigError
    from neucov.kalman.kalman_config import Strategy

    if text is None:
        return None
    known = list(get_args(Strategy))
    names = [v.strip() for v in text.split(",")]
    for name in names:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"did you mean {close[0]}? " if close else ""
            raise ConfigError(
                f"{option} {text!r}: unknown strategy {name!r}; {hint}known: {', '.join(known)}"
            )
    return names


def _sequence_names(sequences: list[str] | None) -> list[str] | None:
    """Sequence names as the library checks them (a name, never a path), or None."""
    from neucov.datasets.reader import check_sequence_name

    return [check_sequence_name(s) for s in sequences] if sequences else None


def _sequence_dataset(catalog, name: str) -> Path:
    """The folder of a sequence dataset; ConfigError for a name that is not one (a table's folder
    must never receive simulated sequences)."""
    from neucov.errors import ConfigError

    entry = catalog.entry(name)
    if entry.type != "kitti_odometry":
        raise ConfigError(
            f"--dataset {name!r} is a {entry.type}, not a sequence dataset; sequence datasets: "
            f"{', '.join(catalog.sequence_datasets())}"
        )
    return catalog.path(name)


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
        import click

        try:
            return fn(*args, **kwargs)
        except NeucovError as exc:
            _error(str(exc))
            raise typer.Exit(2) from None
        except (typer.Exit, click.exceptions.Exit, click.ClickException, click.exceptions.Abort):
            raise
        except MemoryError:
            _error("out of memory: lower the sizes of the run (--set ...) or free memory")
            raise typer.Exit(1) from None
        except Exception as exc:  # a bug, not a user error: one line here, the trace in a file
            _error(f"unexpected {type(exc).__name__}: {exc} (traceback: {_save_traceback()})")
            raise typer.Exit(1) from None

    return wrapper


def _error(message: str) -> None:
    # One line: newlines of a multi-line message are joined (greppable, one per error).
    text = " ".join(message.split("\n"))
    console.print(f"[bold red]error:[/] {rich_escape(text)}", highlight=False, markup=True)


def _save_traceback() -> str:
    import tempfile
    import traceback

    fd, path = tempfile.mkstemp(prefix="neucov-traceback-", suffix=".txt")
    with open(fd, "w") as f:
        f.write(traceback.format_exc())
    return path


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
    sequence: Annotated[
        list[str] | None,
        typer.Option(
            "--sequence", "-s", help="Sequence name(s) to write, repeatable; default: 00."
        ),
    ] = None,
    dataset: Annotated[str, typer.Option(help="Catalog dataset to write into.")] = "sim",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
) -> None:
    """Simulate a drive with the built-in HDL-64E simulator, in the KITTI odometry layout."""
    from rich.progress import Progress

    from neucov.sim import simulate_sequence

    sequences = _sequence_names(sequence) or ["00"]
    cfg = _config(profile, overrides)
    root = _sequence_dataset(_catalog(), dataset)
    for seq in sequences:
        with Progress(console=console) as progress:
            task = progress.add_task(f"simulating sequence {seq}", total=cfg.sim.n_scans)

            def tick(done: int, total: int, task=task, progress=progress) -> None:
                progress.update(task, completed=done, total=total)

            result = simulate_sequence(root, seq, cfg.sim, progress=tick)
        segs = ", ".join(f"{k}: {len(v)}" for k, v in result.segments.items())
        out.print(
            f"wrote {result.n_scans} scans to {root}/sequences/{seq} "
            f"in {result.seconds:.1f} s ({segs})"
        )


# -- info -------------------------------------------------------------------------------------


@app.command()
@handle_errors
def info(
    name: Annotated[str | None, typer.Argument(help="A catalog dataset or table name.")] = None,
    sequence: Annotated[
        list[str] | None,
        typer.Option("--sequence", "-s", help="Sequence(s) of a sequence dataset, repeatable."),
    ] = None,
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
        table = Table("name", "type", "location", title=str(catalog.file))
        # Wrapped at word boundaries, never cut: the description is the entry's documentation.
        table.add_column("description", overflow="fold", ratio=1, min_width=30)
        for entry in catalog.entries.values():
            loc = entry.get("path") or entry.get("uri") or entry.get("name") or ""
            table.add_row(entry.name, entry.type, str(loc), " ".join(entry.description.split()))
        out.print(table)
        out.print(f"profiles: {', '.join(catalog.profiles)}")
        return
    entry = catalog.entry(name)
    if entry.type == "kitti_odometry":
        sequences = catalog.require_sequences(name, _sequence_names(sequence))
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

        root = catalog.table_uri(name)
        if not tables.exists(root):
            out.print(f"{name}: no table at {root} yet (absent: 0 rows)", markup=False)
            return
        con = open_read_only({name: root})
        if name in connection_errors(con):
            raise DataError(f"table {name} cannot be read: {connection_errors(con)[name]}")
        try:
            result = table_summary(con, name, root)
        finally:
            con.close()
        _print_arrow(result, title=f"{name} (version {tables.version(root)})")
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
    list[str] | None,
    typer.Option("--sequence", "-s", help="Sequence(s), repeatable: -s 00 -s 01; default: all."),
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


class _ThroughConsole:
    """A Prefect console handler's console that prints on the progress bar's console (above the
    bar), as plain text: a log message is not rich markup."""

    def __init__(self, target: Console):
        self._target = target

    def __getattr__(self, name):
        return getattr(self._target, name)

    def print(self, *objects, **kwargs) -> None:
        self._target.print(*objects, **{"markup": False, "highlight": False, **kwargs})


def _run_with_table_progress(fn, roots: dict, sequences: list[str], total: int, label: str):
    """Run fn() in a thread under a progress bar that advances per scan, with elapsed and
    remaining time.

    Scans are counted by the shard tasks (`scan_progress`: threads, worker processes and local
    Dask or Ray workers), or else by the rows that appear in the tables (workers on other
    machines). Log lines print above the bar: the `neucov` logger writes to sys.stderr, which the
    bar redirects, and Prefect's console handlers write through it while the bar shows."""
    import contextvars
    import logging
    import os
    import tempfile
    import threading

    from prefect.logging.handlers import PrefectConsoleHandler
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from neucov.flows import scan_progress
    from neucov.flows.runtime import LEVEL_ENV
    from neucov.generation import job as gen

    result: dict = {}

    def target() -> None:
        try:
            result["value"] = fn()
        except BaseException as exc:  # re-raised in the calling thread
            result["error"] = exc

    loggers = [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]
    handlers = {
        h
        for lg in loggers
        if isinstance(lg, logging.Logger)
        for h in lg.handlers
        if isinstance(h, PrefectConsoleHandler)
    }
    start = gen.rows_written(roots, sequences)
    with tempfile.TemporaryDirectory(prefix="neucov-progress-") as folder:

        def count() -> int:
            rows = gen.rows_written(roots, sequences) - start
            return min(max(rows, scan_progress.scans_finished(folder)), total)

        # Read by the shard tasks. Worker processes write to the terminal directly, past the
        # bar: while it shows they print warnings and errors only (all lines reach Prefect's UI).
        child_env = {
            scan_progress.ENV: folder,
            "PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL": "WARNING",
            LEVEL_ENV: "WARNING",
        }
        previous = {k: os.environ.get(k) for k in child_env}
        os.environ.update(child_env)
        # The flow's thread sees this thread's Prefect settings (the command's API URL).
        thread = threading.Thread(
            target=contextvars.copy_context().run, args=(target,), daemon=True
        )
        with Progress(
            "[progress.description]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            "scans",
            TimeElapsedColumn(),
            "remaining",
            TimeRemainingColumn(),
            console=console,
        ) as progress:
            consoles = {h: h.console for h in handlers}
            for h in handlers:  # lines printed on the bar's console land above it
                h.console = _ThroughConsole(console)
            try:
                task = progress.add_task(label, total=total)
                thread.start()
                while thread.is_alive():
                    thread.join(0.5)
                    progress.update(task, completed=count())
                progress.update(task, completed=count())
            finally:
                for h, c in consoles.items():
                    h.console = c
                for k, v in previous.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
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
    allow_failures: Annotated[
        bool,
        typer.Option(
            "--allow-failures",
            help="Exit 0 when some frames failed (the summary still names them); default: 1.",
        ),
    ] = False,
    keep_stale: Annotated[
        bool,
        typer.Option(
            "--keep-stale",
            help="Keep rows whose inputs changed since they were written; default: rebuild.",
        ),
    ] = False,
) -> None:
    """Generate the covariance dataset (Prefect flow `generate_covariances`).

    Exit 0 when every planned frame has its row, 1 when frames failed (each named with its
    cause; --allow-failures makes that 0), 2 when the run could not start or stopped."""
    from neucov import tables
    from neucov.generation import job as gen
    from neucov.generation.splits import SplitPlanError

    catalog = _catalog()
    cfg = _config(profile, overrides)
    sequences = catalog.require_sequences(dataset, sequence)
    ranges = _frame_ranges(sequence, frames)
    readers = {seq: catalog.open_sequence(dataset, seq) for seq in catalog.sequences(dataset)}
    roots = {name: catalog.table_uri(name) for name in gen.TABLES}
    try:
        shards, _ = gen.plan(readers, cfg, sequences, ranges, table_roots=roots)
    except SplitPlanError as exc:
        if exc.replan is None:
            raise
        import shlex

        command = shlex.join(["neucov", *sys.argv[1:], "--set", exc.replan])
        raise SplitPlanError(f"{exc}; the command: {command}") from None
    total = sum(len(s.frames) for s in shards)
    if dry_run:
        from neucov.generation import eta

        plan = eta.dry_run(readers, shards, cfg, roots, retry_failed, not keep_stale)
        _print_markdown(plan.markdown())
        return
    for root in roots.values():  # before a Prefect server starts for nothing
        tables.check_writable(root)
    with _prefect():
        from neucov.flows.generate import generate_covariances

        spec = _spec(profile, overrides, dataset, check_tracking=False, config=cfg)
        try:
            summary = _run_with_table_progress(
                lambda: generate_covariances(
                    spec=spec,
                    sequences=sequences,
                    frame_ranges=ranges,
                    retry_failed=retry_failed,
                    rebuild_stale=not keep_stale,
                    allow_failures=allow_failures,
                ),
                roots,
                sequences,
                total,
                f"covariances {dataset}:{','.join(sequences)}",
            )
        except gen.IncompleteGenerationError as exc:
            if exc.summary.get("markdown"):
                _print_markdown(exc.summary["markdown"])
            from rich.markup import escape

            console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
            raise typer.Exit(2 if exc.summary.get("shards_failed") else 1) from None
    _print_markdown(summary["markdown"])


CronOpt = Annotated[str, typer.Option(help='Cron schedule in UTC, e.g. "0 2 * * *".')]
DownstreamOpt = Annotated[
    bool,
    typer.Option(
        "--downstream/--no-downstream",
        help="Also serve the later stages: training when a generation run wrote new rows, the "
        "Kalman evaluation when a training run completed.",
    ),
]


def _serve(stage: str, cron: str, name: str, parameters: dict, downstream: dict | None, dataset):
    """Serve `stage` (and the stages after it when `downstream`) until Ctrl-C; the triggers'
    automations are deleted when serving stops."""
    from neucov.flows.deployments import STAGES, serve_deployments

    later = {"generate": "training and evaluation", "train": "evaluation", "evaluate": ""}
    out.print(
        f"serving deployment {STAGES[stage][0].name}/{name} on cron {cron!r} (UTC)"
        + (f" with {later[stage]} downstream" if downstream and later[stage] else "")
        + " (Ctrl-C stops; schedules pause, triggers are removed)"
    )
    removed = serve_deployments(stage, name, cron, parameters, downstream, dataset)
    for dep in removed:
        out.print(f"removed the trigger of {dep}")


def _schedule_spec(profile: str, overrides: list[str] | None, dataset: str, cron: str) -> dict:
    """The spec parameter of a scheduled deployment, after checking the cron string and that a
    server is there."""
    import os

    from neucov.errors import ConfigError

    _check_cron(cron)
    if not os.environ.get("PREFECT_API_URL"):
        raise ConfigError(
            "scheduling needs a running Prefect server: start `prefect server start` and set "
            "PREFECT_API_URL=http://127.0.0.1:4200/api"
        )
    from neucov.flows.runtime import check_prefect_api

    check_prefect_api(os.environ["PREFECT_API_URL"])
    # Not resolved: every scheduled run reads the catalog's profile as it is when it starts.
    spec = _spec(profile, overrides, dataset, check_tracking=False, resolve=False)
    return {"spec": spec.model_dump(mode="json", exclude={"config"})}


@schedule_app.command("generate")
@handle_errors
def schedule_generate(
    cron: CronOpt,
    dataset: Annotated[str, typer.Option(help="Catalog sequence dataset.")] = "sim",
    sequence: SequenceOpt = None,
    frames: FramesOpt = None,
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    name: Annotated[str, typer.Option(help="Deployment name.")] = "generate-covariances",
    downstream: DownstreamOpt = False,
) -> None:
    """Serve `generate_covariances` as a scheduled deployment (needs `prefect server start` and
    PREFECT_API_URL; the temporary server of a single run cannot schedule).

    Every deployment has a concurrency limit of 1 with the CANCEL_NEW strategy: a run that
    would start while the previous one still holds the slot (a nightly cron on a job of many
    hours) is cancelled instead of stacking on the same shards."""
    sequence = _sequence_names(sequence)
    ranges = _frame_ranges(sequence, frames)
    common = _schedule_spec(profile, overrides, dataset, cron)
    generation = {"sequences": sequence, "frame_ranges": ranges, **common}
    _serve("generate", cron, name, generation, common if downstream else None, dataset)


@schedule_app.command("train")
@handle_errors
def schedule_train(
    cron: CronOpt,
    dataset: Annotated[str, typer.Option(help="Catalog sequence dataset.")] = "sim",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    name: Annotated[str, typer.Option(help="Deployment name.")] = "train-covariance-model",
    downstream: DownstreamOpt = False,
) -> None:
    """Serve `train_covariance_model` as a scheduled deployment (on the covariances table as
    it is when each run starts), optionally with the Kalman evaluation after each run."""
    common = _schedule_spec(profile, overrides, dataset, cron)
    _serve("train", cron, name, common, common if downstream else None, dataset)


@schedule_app.command("evaluate")
@handle_errors
def schedule_evaluate(
    cron: CronOpt,
    dataset: Annotated[str, typer.Option(help="Catalog sequence dataset.")] = "sim",
    sequence: SequenceOpt = None,
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    name: Annotated[str, typer.Option(help="Deployment name.")] = "evaluate-kalman",
) -> None:
    """Serve `evaluate_kalman` (the Kalman filter with the registered champion) as a scheduled
    deployment."""
    sequence = _sequence_names(sequence)
    common = _schedule_spec(profile, overrides, dataset, cron)
    _serve("evaluate", cron, name, {"sequences": sequence, **common}, None, dataset)


def _check_cron(cron: str) -> None:
    """A ConfigError for a cron string Prefect would refuse, before any server is contacted."""
    from pydantic import ValidationError

    from neucov.errors import ConfigError

    try:
        from prefect.client.schemas.schedules import CronSchedule

        CronSchedule(cron=cron)
    except ValidationError:
        raise ConfigError(
            f"--cron {cron!r}: not a cron schedule (five fields: minute hour day month "
            'weekday, e.g. "0 2 * * *")'
        ) from None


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
    _sequence_dataset(catalog, dataset)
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
    table_version: TableVersionOpt = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """Train the covariance model (flow `train_covariance_model`), log it to MLflow."""

    versions = _parse_versions(table_version or [], {"covariances": None})
    if init_from:
        from neucov.flows.tracking import check_model_source

        init_from = _model_uri(init_from, "--init-from")
        check_model_source(init_from, _catalog(), trust_model_code)  # before any work starts
        overrides = [*(overrides or []), f"train.init_from={init_from}"]
    if "covariances" in versions:
        overrides = [*(overrides or []), f"train.table_version={versions['covariances']}"]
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
    size_list = _numbers("--sizes", sizes, int, minimum=1) if sizes else None
    seed_list = _numbers("--seeds", seeds, int, minimum=0)
    spec = _spec(profile, overrides, dataset)
    with _prefect():
        from neucov.flows.train import learning_curve_flow

        result = learning_curve_flow(spec=spec, sizes=size_list, seeds=seed_list)
    out.print(result["markdown"])
    out.print(f"plot: {result['plot']}")


@app.command("evaluate-model")
@handle_errors
def evaluate_model_command(
    dataset: DatasetOpt = "sim",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    model_uri: ModelUrisOpt = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """KL and MAE on the test split (the paper's Table 2) next to the baselines."""
    uris = _named_model_uris(model_uri)
    if uris:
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
    model_uri: ModelUriOpt = None,
    strategies: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated: fixed, fixed_test_mean, fixed_predicted, untrained, "
            "predicted, predicted_uncalibrated, oracle_own_map, oracle_other_draws, hessian, "
            "censi, hessian_icp, censi_icp (closed forms at the ICP result)."
        ),
    ] = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """Kalman filter with IMU motion model and ICP corrections: ADE/FDE/NEES per strategy."""
    from neucov.evaluation import table_markdown

    strategy_list = _strategies(strategies)
    model_uri = _model_uri(model_uri) if model_uri else None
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
            strategies=strategy_list,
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
            help="Sequence(s) to choose on, repeatable (any but the test split's); default: the "
            "split's validation sequences.",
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
    model_uri: ModelUriOpt = None,
    trust_model_code: TrustOpt = False,
) -> None:
    """Choose the filter's IMU noise on validation sequences (flow `tune_kalman`): a grid of
    gyro x accel values on one ICP chain per sequence; test sequences are refused."""
    gyros = _numbers("--gyro", gyro, float, minimum=0.0)
    accels = _numbers("--accel", accel, float, minimum=0.0)
    _strategies(select, "--select")
    model_uri = _model_uri(model_uri) if model_uri else None
    sequence = _catalog().require_sequences(dataset, sequence) if sequence else None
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
def report(
    dataset: DatasetOpt = "sim",
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    output: Annotated[
        Path | None,
        typer.Option(help="Folder to write into (default: ${data_root}/reports/report)."),
    ] = None,
    kf_hash: Annotated[
        str | None,
        typer.Option(help="Kalman evaluation to report (default: the newest on these data)."),
    ] = None,
    readme: Annotated[
        Path | None,
        typer.Option(
            help="Also write the summary into this file's results block (between its "
            "results:begin and results:end lines), e.g. README.md."
        ),
    ] = None,
) -> None:
    """The results report from the tables: report.md, report.json, summary.md and the
    figures."""
    from neucov.flows.report import build_report

    if readme is not None and not readme.is_file():
        raise typer.BadParameter(f"{readme}: no such file", param_hint="--readme")
    result = build_report(_catalog(), _config(profile, overrides), dataset, output, kf_hash)
    for path in result.files:
        out.print(str(path))
    if readme is not None:
        from neucov.evaluation.report_build import splice_summary

        splice_summary(readme, result.data)
        out.print(f"{readme}: results block rewritten")


@app.command()
@handle_errors
def demo(
    profile: ProfileOpt = "demo",
    overrides: SetOpt = None,
    sequence: Annotated[
        str | None,
        typer.Option(
            "--sequence",
            "-s",
            help="One sequence to simulate and process (default: the profile's sim.sequences).",
        ),
    ] = None,
) -> None:
    """The whole pipeline on the built-in simulator: simulate -> covariances -> train ->
    Table 2 -> Kalman filter (Table 3) -> summary."""

    sequence = _sequence_names([sequence])[0] if sequence else None
    t0 = time.perf_counter()
    spec = _spec(profile, overrides)
    with _prefect():
        from neucov.flows.pipeline import neucov_pipeline

        result = neucov_pipeline(spec=spec, sequence=sequence)
    _print_markdown(result["markdown"])
    out.print(f"\ndone in {time.perf_counter() - t0:.0f} s")


# -- sql --------------------------------------------------------------------------------------


def _print_arrow(
    table, title: str | None = None, max_rows: int = 200, caption: str | None = None
) -> None:
    """A table on the terminal. Every cell, header and title is printed literally (Text
    objects: a value such as 'a[i]b' or '[/x]' is not Rich markup)."""
    from rich.table import Table
    from rich.text import Text

    view = Table(
        title=None if title is None else Text(title),
        caption=None if caption is None else Text(caption),
    )
    for column in table.column_names:
        view.add_column(Text(column))
    for row in table.slice(0, max_rows).to_pylist():
        view.add_row(*(Text(_fmt(v)) for v in row.values()))
    out.print(view)
    if table.num_rows > max_rows:
        out.print(f"... {table.num_rows - max_rows} more rows (use --format csv)", markup=False)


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
    query: Annotated[
        str | None, typer.Argument(help="One DuckDB SELECT over the table views.")
    ] = None,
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
    as_of: Annotated[
        list[str] | None,
        typer.Option(
            "--as-of",
            help="Read a table as it was at a moment (its newest version committed then): "
            "TABLE=2026-12-20T10:00:00 (UTC unless a zone is given), or the moment alone for "
            "covariances.",
        ),
    ] = None,
    config_hash: Annotated[
        str,
        typer.Option(
            "--config-hash",
            help="Rows of covariances, trials, failures and configs to show: 'latest' (the "
            "newest config hash of each sequence), a config hash, or 'all'.",
        ),
    ] = "latest",
    history: Annotated[
        str | None,
        typer.Option("--history", help="List a table's versions (time, operation, rows) instead."),
    ] = None,
    timeout_s: Annotated[
        float | None,
        typer.Option(
            "--timeout-s", help="Stop the query after this many seconds (catalog sql: timeout_s)."
        ),
    ] = None,
    memory_limit: Annotated[
        str | None,
        typer.Option(
            "--memory-limit",
            help="DuckDB's memory limit: 25% of this machine's, or 4GiB (catalog sql: "
            "memory_limit).",
        ),
    ] = None,
) -> None:
    """Query covariances, trials, failures, predictions and kf_results with SQL (DuckDB).

    Read-only: one SELECT statement; anything else (COPY, CREATE, INSERT, ATTACH, INSTALL, SET,
    a second statement) is refused before it runs, and the query reads no file (the tables'
    folders and logs included) other than through the table views. The views of covariances,
    trials, failures and configs show the latest config hash of each sequence unless
    --config-hash says otherwise; the line on stderr says which."""
    from neucov.errors import ConfigError
    from neucov.sql import SqlLimits, check_read_only

    if fmt not in ("table", "csv", "json", "parquet"):
        raise ConfigError(f"--format {fmt!r}: expected table, csv, json or parquet")
    if fmt == "parquet" and output is None:
        raise ConfigError("--format parquet needs --output FILE")
    catalog = _catalog()
    roots = catalog.tables()
    if history is not None:
        if query is not None:
            raise ConfigError("--history TABLE lists versions; give it without a query")
        result = _table_history(history, roots)
    elif query is None:
        raise ConfigError("give one SELECT statement, or --history TABLE")
    else:
        statement = check_read_only(query)
    if output is not None:
        _check_output(output, roots)
    if history is None:
        versions = _parse_versions(table_version or [], roots)
        for name, version in _parse_as_of(as_of or [], roots).items():
            if name in versions:
                raise ConfigError(f"{name}: give --table-version or --as-of, not both")
            versions[name] = version
        defaults = SqlLimits.from_settings(catalog.sql_settings, str(catalog.file))
        limits = SqlLimits(
            timeout_s=defaults.timeout_s if timeout_s is None else timeout_s,
            memory_limit=defaults.memory_limit if memory_limit is None else memory_limit,
            temp_directory=defaults.temp_directory,
        )
        limits.check("--timeout-s/--memory-limit")
        result, notes = _run_query(statement, roots, versions, config_hash, limits)
        for line in notes:
            console.print(line, markup=False, highlight=False)
    if fmt == "table":
        if history:  # commit times to the second, so the table fits a terminal
            import pyarrow as pa

            when = [t.strftime("%Y-%m-%dT%H:%M:%SZ") for t in result["timestamp"].to_pylist()]
            result = result.set_column(1, "timestamp", pa.array(when, pa.string()))
        _print_arrow(result, title=f"{history} history" if history else None)
        return
    if fmt == "parquet":
        import pyarrow.parquet as pq

        pq.write_table(result, output)
        return
    text = _render_text(result, fmt)
    if output:
        output.write_text(text)
    else:
        sys.stdout.write(text)


def _table_history(name: str, roots: dict):
    """`neucov.table_versions.history_table` of a catalog table, or a ConfigError."""
    from neucov import table_versions, tables
    from neucov.errors import ConfigError

    if name not in roots:
        raise ConfigError(f"--history {name!r}: expected one of {sorted(roots)}")
    if not tables.exists(roots[name]):
        raise ConfigError(f"--history {name}: no table at {roots[name]} yet")
    return table_versions.history_table(roots[name])


def _run_query(statement: str, roots: dict, versions: dict, config_hash: str, limits):
    """The rows of `statement` over the locked, limited views, and the lines to print on
    stderr once it succeeded (which config hashes and versions the views show, which tables are
    unreadable or not written yet): a failed query prints its one error line only."""
    import duckdb

    from neucov import tables
    from neucov.errors import ConfigError, DataError
    from neucov.sql import connection_errors, open_read_only, run, shown_config_hashes

    con = open_read_only(
        roots, versions, config_hash=None if config_hash == "all" else config_hash, limits=limits
    )
    notes = [
        f"warning: table {name} cannot be read; queries that read it fail: {why}"
        for name, why in connection_errors(con).items()
    ]
    seen = [shown_config_hashes(con).describe()]
    seen += [f"{n} at version {v}" for n, v in sorted(versions.items())]
    absent = [n for n, r in roots.items() if not tables.exists(r)]
    if absent:
        seen.append(f"not written yet (empty): {', '.join(absent)}")
    notes.append("note: " + "; ".join(seen))
    try:
        return run(con, statement, limits.timeout_s), notes
    except duckdb.Error as exc:
        damaged = {n: tables.damaged_files(r) for n, r in roots.items()}
        damaged = {n: f for n, f in damaged.items() if f}
        if damaged:
            raise DataError(
                f"damaged data file(s): {damaged}; the query failed with: {exc}"
            ) from None
        raise ConfigError(f"SQL error: {exc}") from None
    finally:
        # Closed here, while Arrow's threads are alive (see neucov.tables: atexit).
        con.close()


def _check_output(output: Path, roots: dict) -> None:
    """Refuse an --output inside a table's folder (a file there can break the table) or in a
    folder that does not exist."""
    from neucov import tables
    from neucov.errors import ConfigError

    target = output.expanduser().resolve()
    for name, root in roots.items():
        if tables.is_remote(root):
            continue
        folder = Path(tables.location(root))
        if target == folder or folder in target.parents:
            raise ConfigError(
                f"--output {output}: inside table {name}'s folder {folder}; a file there can "
                "break the table. Write it elsewhere"
            )
    if not target.parent.is_dir():
        raise ConfigError(f"--output {output}: folder {target.parent} does not exist")
    if target.is_dir():
        raise ConfigError(f"--output {output}: is a folder; give a file name")


def _parse_versions(items: list[str], roots: dict) -> dict[str, int]:
    """--table-version TABLE=V (V alone: covariances), each checked against the versions the
    table has (an error lists them). ``roots``: table name -> location, or None where only the
    form can be checked yet (no catalog read)."""
    from neucov import table_versions as tv
    from neucov.errors import ConfigError, DataError

    versions = {}
    for item in items:
        name, _, value = item.rpartition("=")
        name = name or "covariances"
        if name not in roots or not value.isdigit():
            raise ConfigError(
                f"--table-version {item!r}: expected TABLE=VERSION with TABLE one of "
                f"{sorted(roots)}, or a version number for covariances"
            )
        if roots[name] is None:
            versions[name] = int(value)
            continue
        try:
            versions[name] = tv.check_version(roots[name], int(value))
        except DataError as exc:
            raise ConfigError(f"--table-version {item}: table {name} at {exc}") from None
    return versions


def _parse_as_of(items: list[str], roots: dict) -> dict[str, int]:
    """--as-of TABLE=MOMENT (MOMENT alone: covariances) as the version each table had then."""
    from neucov import table_versions as tv
    from neucov.errors import ConfigError, DataError

    versions = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            name, value = "covariances", item
        if name not in roots:
            raise ConfigError(
                f"--as-of {item!r}: expected TABLE=TIMESTAMP with TABLE one of {sorted(roots)}, "
                "or a timestamp for covariances"
            )
        try:
            versions[name] = tv.version_as_of(roots[name], tv.parse_timestamp(value))
        except DataError as exc:
            raise ConfigError(f"--as-of {item}: table {name} at {exc}") from None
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
