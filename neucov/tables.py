"""The tables of neucov: Delta Lake tables with transactions, versions and idempotent writes.

Every table is a Delta table at its root (a local folder or an ``s3://`` URL), partitioned by
``sequence``, a string column (so pandas, Polars and DuckDB read ``'00'``, never the integer 0).
Every write is a merge on the table's key (:data:`KEYS`):

- insert-only tables (covariances, trials, configs): a row whose key is already there is left as
  it is, so whatever the frame range, shard size, retries or concurrency, a key has exactly one
  row and no run ever removes or rewrites another run's rows;
- upsert tables (failures, predictions, kf_results): a row replaces the one with its key.

Concurrent writers are serialised by Delta's optimistic concurrency: a merge that read a version
another writer has since changed fails to commit and is retried against the new version, so two
overlapping jobs cannot both insert the same key. On S3 that rests on the store's conditional
writes, which each process checks before its first write there (:mod:`neucov.object_store`).
Each commit carries the provenance of the process that made it (neucov version and commit,
Open3D, torch, DuckDB, deltalake, host, the ICP backend) in its commit metadata; ``history``
returns it. Readers name a version to read the table as it was.

Plain Parquet folders written by neucov before Delta (``sequence=XX/*.parquet``) are converted
in place on first use, their files kept under ``_legacy_parquet/``, never deleted.
"""

from __future__ import annotations

import atexit
import functools
import gc
import logging
import os
import platform
import random
import re
import shutil
import socket
import subprocess
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads

from neucov.errors import DataError, NeucovError
from neucov.object_store import StoreNotAtomicError, require_atomic_commits, storage_options

log = logging.getLogger(__name__)

# Arrow objects caught in reference cycles (datasets, scanners, DuckDB views over them) would
# otherwise be freed in the interpreter's final teardown, after Arrow's thread pools are gone, and
# a still-joinable native thread aborts the process ("terminate called without an active
# exception", exit 134). Measured on a generation job run four times over the same tables: 8 of
# 24 runs aborted before this line (every one a re-run with nothing left to do), 0 of 16 re-runs
# with it; apache/arrow#34314 describes the same abort. Collecting them at exit, while Arrow is
# alive, joins those threads in order.
atexit.register(gc.collect)


class TableWriteError(NeucovError):
    """A table could not be written (read-only folder, full disk, unreachable store).

    Fatal for a run: every later write would fail too, so the run stops at once.
    """


def _fixed(n: int) -> pa.DataType:
    return pa.list_(pa.float64(), n)


_TS = pa.timestamp("us", tz="UTC")

SCHEMAS: dict[str, pa.Schema] = {
    "covariances": pa.schema(
        [
            ("frame", pa.int32()),
            ("split", pa.string()),
            ("n_trials", pa.int32()),
            ("cov", _fixed(36)),
            ("mean", _fixed(6)),
            ("cov_centered", _fixed(36)),
            ("cov_hessian", _fixed(36)),
            ("cov_censi", _fixed(36)),
            ("cov_hessian_icp", _fixed(36)),
            ("cov_censi_icp", _fixed(36)),
            ("cov_regrid_icp", _fixed(36)),
            ("regime", pa.string()),
            ("cov_converged", _fixed(36)),
            ("n_converged", pa.int32()),
            ("p_wrong_minimum", pa.float64()),
            ("n_scan_points", pa.int32()),
            ("n_map_points", pa.int32()),
            ("n_map_scans", pa.int32()),
            ("edge_policy", pa.string()),
            ("partial_map", pa.bool_()),
            ("frac_off", pa.float64()),
            ("mean_fitness", pa.float64()),
            ("mean_inlier_rmse", pa.float64()),
            ("mean_iterations", pa.float64()),
            ("engine", pa.string()),
            ("config_hash", pa.string()),
            ("inputs_hash", pa.string()),
            ("engine_backend", pa.string()),
            ("seconds", pa.float64()),
            ("frame_seconds", pa.float64()),
            ("created_at", _TS),
        ]
    ),
    "trials": pa.schema(
        [
            ("frame", pa.int32()),
            ("trial", pa.int32()),
            ("xi_init", _fixed(6)),
            ("xi_err", _fixed(6)),
            ("fitness", pa.float64()),
            ("inlier_rmse", pa.float64()),
            ("iterations", pa.int32()),
            ("engine", pa.string()),
            ("config_hash", pa.string()),
            ("inputs_hash", pa.string()),
        ]
    ),
    "failures": pa.schema(
        [
            ("frame", pa.int32()),
            ("stage", pa.string()),
            ("error", pa.string()),
            ("message", pa.string()),
            ("engine", pa.string()),
            ("config_hash", pa.string()),
            ("inputs_hash", pa.string()),
            ("attempts", pa.int32()),
            ("created_at", _TS),
            ("resolved_at", _TS),
        ]
    ),
    "predictions": pa.schema(
        [
            ("frame", pa.int32()),
            ("split", pa.string()),
            ("cov", _fixed(36)),
            ("model_uri", pa.string()),
            ("model_name", pa.string()),
            ("created_at", _TS),
        ]
    ),
    "kf_results": pa.schema(
        [
            ("strategy", pa.string()),
            ("ade_m", pa.float64()),
            ("fde_m", pa.float64()),
            ("nees_mean", pa.float64()),
            ("nees_lower", pa.float64()),
            ("nees_upper", pa.float64()),
            ("nees_frac_inside", pa.float64()),
            ("nis_mean", pa.float64()),
            ("nis_lower", pa.float64()),
            ("nis_upper", pa.float64()),
            ("n_frames", pa.int32()),
            ("n_measured", pa.int32()),
            ("imu_source", pa.string()),
            ("extrinsic_source", pa.string()),
            ("measurement_mode", pa.string()),
            ("skipped_reason", pa.string()),
            ("model_uri", pa.string()),
            ("config_hash", pa.string()),
            ("created_at", _TS),
            ("seed", pa.int32()),
            ("regime", pa.string()),
            ("n_runs", pa.int32()),
            ("ade_mean_runs_m", pa.float64()),
            ("ade_ci95_low_m", pa.float64()),
            ("ade_ci95_high_m", pa.float64()),
        ]
    ),
    # Not partitioned: one row per config hash, the configuration that produced it (JSON).
    "configs": pa.schema(
        [
            ("config_hash", pa.string()),
            ("profile", pa.string()),
            ("config", pa.string()),
            ("provenance", pa.string()),
            ("created_at", _TS),
            ("split_plan", pa.string()),
        ]
    ),
}

#: The key of each table: exactly one row per key.
KEYS: dict[str, tuple[str, ...]] = {
    "covariances": ("sequence", "frame", "config_hash", "engine"),
    "trials": ("sequence", "frame", "trial", "config_hash", "engine"),
    "failures": ("sequence", "frame", "config_hash", "engine"),
    "predictions": ("sequence", "frame", "model_uri"),
    "kf_results": ("sequence", "strategy", "config_hash", "seed"),
    "configs": ("config_hash",),
}

#: Columns a row may leave out (they are null then): bookkeeping, not results.
OPTIONAL_COLUMNS: dict[str, frozenset[str]] = {
    "covariances": frozenset(
        {
            "inputs_hash",
            "engine_backend",
            "frame_seconds",
            "cov_hessian_icp",
            "cov_censi_icp",
            "cov_regrid_icp",
        }  # fmt: skip
    ),
    "trials": frozenset({"inputs_hash"}),
    "failures": frozenset({"inputs_hash", "attempts", "resolved_at"}),
    "configs": frozenset({"split_plan"}),
}

#: Tables whose rows, once written, are never replaced (the Monte Carlo results)...
INSERT_ONLY = frozenset({"covariances", "trials", "configs"})

#: ... except by a row built from other inputs: a row of these tables whose fingerprint column
#: differs from the one being written (a scan of its local map was fixed or changed since) is
#: replaced, all its columns; a row of the same inputs is kept as it is. The replaced version
#: stays in the table's history.
REPLACED_WHEN_CHANGED: dict[str, str] = {"covariances": "inputs_hash", "trials": "inputs_hash"}

#: Columns an upsert computes from the row it replaces (t) instead of taking the new one (s).
MATCH_UPDATES: dict[str, dict[str, str]] = {"failures": {"attempts": "t.attempts + 1"}}

#: Tables without a sequence partition.
UNPARTITIONED = frozenset({"configs"})

#: Columns that hold fixed-size arrays, with their lengths: DuckDB views cast them back.
ARRAY_COLUMNS: dict[str, dict[str, int]] = {
    name: {f.name: f.type.list_size for f in schema if pa.types.is_fixed_size_list(f.type)}
    for name, schema in SCHEMAS.items()
}

#: How often a merge that lost a commit race is retried before the write is given up.
MAX_COMMIT_ATTEMPTS = 60


def table_schema(name: str) -> pa.Schema:
    """The schema of a table as stored: ``sequence`` (string) first, then SCHEMAS[name]."""
    schema = SCHEMAS[name]
    if name in UNPARTITIONED:
        return schema
    return pa.schema([pa.field("sequence", pa.string()), *schema])


def to_table(name: str, rows: Sequence[dict[str, Any]], sequence: str | None = None) -> pa.Table:
    """Rows (dicts, numpy arrays allowed for list columns) to a table with the named schema.

    With `sequence`, the partition column is added (every row of one sequence). Raises
    DataError naming the column when a row does not fit (missing column, wrong length).
    """
    schema = SCHEMAS[name]
    columns: dict[str, list[Any]] = {f.name: [] for f in schema}
    optional = OPTIONAL_COLUMNS.get(name, frozenset())
    for i, row in enumerate(rows):
        missing = set(columns) - set(row) - optional
        if missing:
            raise DataError(f"table {name}: row {i} lacks columns {sorted(missing)}")
        for f in schema:
            value = row.get(f.name)
            if pa.types.is_fixed_size_list(f.type) and value is not None:
                value = np.asarray(value, dtype=np.float64).reshape(-1)
                if value.size != f.type.list_size:
                    raise DataError(
                        f"table {name}: row {i} column {f.name} has {value.size} values, "
                        f"expected {f.type.list_size}"
                    )
                value = value.tolist()
            columns[f.name].append(value)
    table = pa.table(
        {f.name: pa.array(columns[f.name], type=f.type) for f in schema}, schema=schema
    )
    if sequence is not None:
        table = table.add_column(0, "sequence", pa.array([str(sequence)] * len(table), pa.string()))
    return table


# -- locations --------------------------------------------------------------------------------


def is_remote(root: str | Path) -> bool:
    return "://" in str(root)


def location(root: str | Path) -> str:
    """The URI deltalake takes: an absolute local path, or the URL unchanged."""
    return str(root) if is_remote(root) else str(Path(root).expanduser().resolve())


def _require_atomic_commits(root: str | Path) -> None:
    """Refuse, before the first write, an S3 store that would let concurrent commits replace
    each other (see :mod:`neucov.object_store`)."""
    try:
        require_atomic_commits(root)
    except (StoreNotAtomicError, OSError) as exc:
        raise TableWriteError(f"table root {root}: {exc}") from exc


def exists(root: str | Path) -> bool:
    """Whether a Delta table is at root. Creates nothing: a local root without a ``_delta_log``
    folder is no table (deltalake would create the folder it is asked about)."""
    from deltalake import DeltaTable

    if not is_remote(root) and not (Path(location(root)) / "_delta_log").is_dir():
        _migrate_legacy(root)
        if not (Path(location(root)) / "_delta_log").is_dir():
            return False
    return DeltaTable.is_deltatable(location(root), storage_options=storage_options(root))


def error_text(exc: BaseException) -> str:
    """``Type: message`` of a deltalake (Rust) error without the backtrace its message carries
    when RUST_BACKTRACE is set (lines ``   0: <unknown>`` ...)."""
    lines = []
    for line in str(exc).splitlines():
        if re.match(r"\s*\d+: ", line) or line.strip().lower().startswith("stack backtrace"):
            break
        lines.append(line.rstrip())
    text = " ".join(line.strip() for line in lines if line.strip())
    return f"{type(exc).__name__}: {text}"


def open_table(root: str | Path, version: int | None = None):
    """The DeltaTable at root (at `version` when given), or None when there is none yet.

    A version the table does not have is a DataError listing the versions it has; a table whose
    log cannot be read is a DataError naming the cause."""
    from deltalake import DeltaTable

    if not exists(root):
        if version is not None:
            raise DataError(f"no table here, so no version {version}", path=root)
        return None
    try:
        dt = DeltaTable(location(root), storage_options=storage_options(root))
    except Exception as exc:  # deltalake raises several types for a bad log
        raise DataError(f"cannot open the table: {error_text(exc)}", path=root) from exc
    if version is not None:
        from neucov.table_versions import check_version

        check_version(root, int(version))
        try:
            dt.load_as_version(int(version))
        except Exception as exc:
            raise DataError(f"cannot read version {version}: {error_text(exc)}", path=root) from exc
    return dt


def version(root: str | Path) -> int | None:
    """The table's current version (None when there is no table)."""
    dt = open_table(root)
    return None if dt is None else int(dt.version())


def dataset(root: str | Path, name: str, version: int | None = None) -> pads.Dataset:
    """The table as an Arrow dataset (lazy; at `version` when given); empty when none yet."""
    dt = open_table(root, version)
    if dt is None:
        return empty_dataset(name)
    if is_remote(root):
        return dt.to_pyarrow_dataset()
    # A local table is read through Arrow's own file system. deltalake's default wraps its Rust
    # store in Python file objects, so Arrow's I/O threads call into Python; one still doing so
    # when the interpreter exits is stopped inside C++ and aborts the process ("terminate
    # called without an active exception", exit 134: apache/arrow#34314, #50482).
    import pyarrow.fs as pafs

    return dt.to_pyarrow_dataset(
        filesystem=pafs.SubTreeFileSystem(location(root), pafs.LocalFileSystem())
    )


def empty_dataset(name: str) -> pads.Dataset:
    return pads.dataset(table_schema(name).empty_table())


def read(
    root: str | Path,
    name: str,
    columns: Iterable[str] | None = None,
    filter: pads.Expression | None = None,
    version: int | None = None,
) -> pa.Table:
    """Rows of a table (optionally some columns, a filter and a version)."""
    ds = dataset(root, name, version)
    cols = list(columns) if columns else None
    try:
        return ds.to_table(columns=cols, filter=filter)
    except (OSError, pa.ArrowException) as exc:
        raise DataError(describe_read_error(root, exc), path=root) from exc


def history(root: str | Path) -> list[dict[str, Any]]:
    """The table's commits, newest first, with their provenance metadata."""
    dt = open_table(root)
    return [] if dt is None else list(dt.history())


# -- provenance -------------------------------------------------------------------------------


@functools.cache
def _static_provenance() -> dict[str, str]:
    import importlib.metadata as md

    import neucov

    out = {"neucov": neucov.__version__, "python": platform.python_version()}
    for dist in ("open3d", "torch", "duckdb", "deltalake", "pyarrow"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = "absent"
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(neucov.__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    out["neucov_commit"] = commit or "unknown"
    out["host"] = socket.gethostname()
    return out


def provenance(**extra: Any) -> dict[str, str]:
    """Who wrote a commit: versions, commit, host, pid, and the caller's extras (engine, backend,
    config hash); all strings, as Delta's commit metadata wants them."""
    return {
        **_static_provenance(),
        "pid": str(os.getpid()),
        **{k: str(v) for k, v in extra.items()},
    }


# -- writes -----------------------------------------------------------------------------------


def _create(root: str | Path, name: str) -> None:
    from deltalake import write_deltalake

    uri = location(root)
    if not is_remote(root):
        Path(uri).mkdir(parents=True, exist_ok=True)
    try:
        write_deltalake(
            uri,
            table_schema(name).empty_table(),
            partition_by=None if name in UNPARTITIONED else ["sequence"],
            mode="append",
            storage_options=storage_options(root),
        )
    except Exception:
        # Another writer created it first; anything else shows on the next open.
        if not exists(root):
            raise


def _predicate(name: str) -> str:
    return " AND ".join(f"t.{k} = s.{k}" for k in KEYS[name])


def write(
    root: str | Path,
    name: str,
    table: pa.Table,
    metadata: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Merge `table` into the named table on its key; returns deltalake's merge metrics.

    Insert-only tables keep existing rows; upsert tables replace them. Lost commit races are
    retried; any other failure to write raises TableWriteError naming the table.
    """
    from deltalake import CommitProperties
    from deltalake.exceptions import CommitFailedError, DeltaError

    table = table.select(table_schema(name).names).cast(table_schema(name))
    if table.num_rows == 0:
        return {"num_target_rows_inserted": 0}
    _check_unique(name, table)
    _require_atomic_commits(root)
    props = CommitProperties(custom_metadata=provenance(**(metadata or {})))
    for attempt in range(MAX_COMMIT_ATTEMPTS):
        try:
            if not exists(root):
                _create(root, name)
            dt = open_table(root)
            merger = dt.merge(
                table,
                predicate=_predicate(name),
                source_alias="s",
                target_alias="t",
                # A column added by a later release joins the table (older rows read null).
                merge_schema=True,
                commit_properties=props,
            )
            if name not in INSERT_ONLY:
                updates = {c: f"s.{c}" for c in table.column_names}
                updates.update(MATCH_UPDATES.get(name, {}))
                merger = merger.when_matched_update(updates)
            elif name in REPLACED_WHEN_CHANGED:
                col = REPLACED_WHEN_CHANGED[name]
                merger = merger.when_matched_update(
                    {c: f"s.{c}" for c in table.column_names},
                    predicate=f"t.{col} IS DISTINCT FROM s.{col}",
                )
            return merger.when_not_matched_insert_all().execute()
        except CommitFailedError:
            # Another writer committed between our read and our commit: read again, retry.
            time.sleep(min(2.0, 0.02 * 2 ** min(attempt, 6)) * (0.5 + random.random()))
        except (OSError, DeltaError, DataError) as exc:
            raise TableWriteError(f"table {name} at {root}: write failed: {_cause(exc)}") from exc
    raise TableWriteError(
        f"table {name} at {root}: {MAX_COMMIT_ATTEMPTS} commit conflicts in a row"
    )


def _cause(exc: BaseException) -> str:
    """The cause of a failed write in one line: a full disk or a read-only folder by name
    (deltalake reports an OS error inside a longer message, sometimes over several lines)."""
    import errno

    text = " ".join(str(exc).split())
    code = getattr(exc, "errno", None)
    known = {errno.ENOSPC: "No space left on device", errno.EROFS: "Read-only file system",
             errno.EACCES: "Permission denied", errno.EDQUOT: "Disk quota exceeded"}  # fmt: skip
    for number, words in known.items():
        if code == number or words.lower() in text.lower():
            return f"{words} ({type(exc).__name__}: {text})"
    return f"{type(exc).__name__}: {text}"


def _check_unique(name: str, table: pa.Table) -> None:
    keys = table.select(list(KEYS[name]))
    if keys.group_by(list(KEYS[name])).aggregate([]).num_rows != table.num_rows:
        raise DataError(f"table {name}: the rows to write repeat a key {KEYS[name]}")


def update(
    root: str | Path, name: str, predicate: str, values: Mapping[str, Any], **meta: Any
) -> None:
    """Set columns to values on the rows that match `predicate`; no-op without a table.

    Datetimes are given to the engine as ISO strings (its typed path mistakes them for ints)."""
    import datetime as dt_

    exprs = {
        k: "'" + v.astimezone(dt_.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ") + "'"
        if isinstance(v, dt_.datetime)
        else repr(v)
        for k, v in values.items()
    }
    from deltalake import CommitProperties
    from deltalake.exceptions import CommitFailedError

    _require_atomic_commits(root)
    for _attempt in range(MAX_COMMIT_ATTEMPTS):
        dt = open_table(root)
        if dt is None:
            return
        try:
            dt.update(
                predicate=predicate,
                updates=exprs,
                commit_properties=CommitProperties(custom_metadata=provenance(**meta)),
            )
            return
        except CommitFailedError:
            time.sleep(0.05 * (0.5 + random.random()))
    raise TableWriteError(
        f"table {name} at {root}: {MAX_COMMIT_ATTEMPTS} commit conflicts in a row"
    )


def check_writable(root: str | Path) -> None:
    """Fail fast, before any work, when the table's folder cannot be written (or, on S3, when
    the store would not keep concurrent commits apart)."""
    if is_remote(root):
        _require_atomic_commits(root)
        return
    folder = Path(location(root))
    probe_dir = folder if folder.exists() else next(p for p in folder.parents if p.exists())
    probe = probe_dir / f".neucov-write-probe-{os.getpid()}"
    try:
        probe.write_bytes(b"x" * 4096)
        probe.unlink()
    except OSError as exc:
        raise TableWriteError(f"table folder {folder} is not writable: {exc}") from exc


def vacuum(root: str | Path, retention_hours: float = 24.0) -> int:
    """Remove data files a killed writer left behind (never committed, older than the retention).

    Returns how many files went. Committed files and files younger than the retention stay, so a
    job running beside this one keeps its own.
    """
    dt = open_table(root)
    if dt is None:
        return 0
    try:
        removed = dt.vacuum(
            retention_hours=int(retention_hours),
            dry_run=False,
            enforce_retention_duration=False,
            full=True,
            # Every version stays readable (training runs name the version they read).
            keep_versions=list(range(dt.version() + 1)),
        )
    except Exception as exc:  # a vacuum that fails loses nothing
        log.warning("vacuum of %s failed: %s", root, exc)
        return 0
    return len(removed)


# -- reading errors ---------------------------------------------------------------------------


def describe_read_error(root: str | Path, exc: BaseException) -> str:
    """A read error, with the table's damaged data files named (their Parquet footers fail)."""
    bad = damaged_files(root)
    text = f"{type(exc).__name__}: {exc}"
    if bad:
        return f"damaged data file(s) {', '.join(bad)} ({text})"
    return text


def damaged_files(root: str | Path) -> list[str]:
    """Data files of the current version whose Parquet footer does not read."""
    import pyarrow.parquet as pq

    dt = open_table(root)
    if dt is None:
        return []
    bad = []
    base = location(root)
    for uri in dt.file_uris():
        path = uri if "://" in uri or uri.startswith("/") else os.path.join(base, uri)
        if is_remote(path):
            continue
        try:
            pq.read_metadata(path)
        except (OSError, pa.ArrowException):
            bad.append(path)
    return bad


# -- plain Parquet folders of earlier releases ----------------------------------------------------


def _migrate_legacy(root: str | Path) -> None:
    """Turn a pre-Delta folder (``sequence=XX/*.parquet``) into a Delta table, keeping its files.

    Rows are de-duplicated on the key (the newest file wins for upsert tables), written as
    version 0, and the old files moved under ``_legacy_parquet/``.
    """
    if is_remote(root):
        return
    folder = Path(location(root))
    if (folder / "_delta_log").exists() or not folder.is_dir():
        return
    legacy = sorted(p for p in folder.glob("sequence=*/*.parquet") if not p.name.startswith("."))
    if not legacy:
        return
    import pyarrow.parquet as pq
    from deltalake import write_deltalake

    name = folder.name
    if name not in SCHEMAS:
        raise DataError(f"cannot migrate a folder of unknown table {name!r}", path=folder)
    pieces = []
    for path in sorted(legacy, key=lambda p: p.stat().st_mtime):
        t = pq.read_table(path)
        t = t.drop_columns([c for c in t.column_names if c == "sequence"])
        seq = path.parent.name.split("=", 1)[1]
        for f in SCHEMAS[name]:
            if f.name not in t.column_names:
                t = t.append_column(f.name, pa.nulls(t.num_rows, f.type))
        pieces.append(
            t.select(SCHEMAS[name].names)
            .cast(SCHEMAS[name])
            .add_column(0, "sequence", pa.array([seq] * t.num_rows, pa.string()))
        )
    merged = pa.concat_tables(pieces)
    # Newest last: keep the last row of each key.
    idx = pa.array(np.arange(merged.num_rows))
    merged = merged.append_column("_i", idx)
    last = merged.group_by(list(KEYS[name])).aggregate([("_i", "max")])["_i_max"]
    merged = merged.take(np.sort(np.asarray(last))).drop_columns(["_i"])
    write_deltalake(str(folder), merged, partition_by=["sequence"], mode="append")
    keep = folder / "_legacy_parquet"
    for path in legacy:
        dest = keep / path.parent.name / path.name
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(path), dest)
    for part in folder.glob("sequence=*"):
        if part.is_dir() and not any(part.iterdir()):
            part.rmdir()
    log.warning(
        "converted %d Parquet file(s) of %s to a Delta table (%d rows); originals kept in %s",
        len(legacy),
        folder,
        merged.num_rows,
        keep,
    )
