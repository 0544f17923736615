"""A table's versions: which exist, which one a reader asked for, and what each commit did.

Every commit of a Delta table is a version. A reader names one (``version=3``) or a moment
(``as_of=2026-12-20T10:00:00``: the newest version committed at or before it, in UTC). A version
that does not exist is an error that lists the ones that do, never an empty table.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path
from typing import Any

import pyarrow as pa

from neucov.errors import DataError

#: Columns of :func:`history_table`.
HISTORY_SCHEMA = pa.schema(
    [
        ("version", pa.int64()),
        ("timestamp", pa.timestamp("ms", tz="UTC")),
        ("operation", pa.string()),
        ("added", pa.int64()),
        ("updated", pa.int64()),
        ("deleted", pa.int64()),
        ("total_rows", pa.int64()),
        ("config_hash", pa.string()),
    ]
)

# Where Delta's operation metrics keep the row counts, by operation (delta-rs names).
_ADDED = ("num_target_rows_inserted", "num_added_rows")
_UPDATED = ("num_target_rows_updated", "num_updated_rows")
_DELETED = ("num_target_rows_deleted", "num_deleted_rows")


def _commits(root: str | Path) -> list[dict[str, Any]]:
    from neucov import tables

    return sorted(tables.history(root), key=lambda h: int(h["version"]))


def versions(root: str | Path) -> list[int]:
    """The versions of the table at root whose commits are in its log, oldest first ([] when
    there is no table)."""
    return [int(h["version"]) for h in _commits(root)]


def describe_versions(found: list[int]) -> str:
    """``0-4, 7`` for [0, 1, 2, 3, 4, 7]; ``none`` for []."""
    if not found:
        return "none (no table yet)"
    runs: list[list[int]] = []
    for v in found:
        if runs and v == runs[-1][-1] + 1:
            runs[-1].append(v)
        else:
            runs.append([v])
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def check_version(root: str | Path, version: int) -> int:
    """``version`` when the table at root has it, else a DataError listing the versions it has."""
    found = versions(root)
    if int(version) not in found:
        raise DataError(
            f"no version {version}; the table's versions are {describe_versions(found)} "
            "(`neucov sql --history TABLE` lists them)",
            path=root,
        )
    return int(version)


def parse_timestamp(text: str) -> dt.datetime:
    """An ISO 8601 moment (``2026-12-20``, ``2026-12-20T10:00:00``, ``...Z``, ``...+01:00``),
    UTC when it names no zone; DataError for anything else."""
    try:
        moment = dt.datetime.fromisoformat(text.strip())
    except ValueError:
        raise DataError(
            f"{text!r} is not a timestamp; expected ISO 8601 such as 2026-12-20T10:00:00 (UTC "
            "unless a zone is given, e.g. 2026-12-20T10:00:00+01:00)"
        ) from None
    return moment.replace(tzinfo=dt.UTC) if moment.tzinfo is None else moment.astimezone(dt.UTC)


def _commit_time(h: dict[str, Any]) -> dt.datetime:
    return dt.datetime.fromtimestamp(int(h["timestamp"]) / 1000, dt.UTC)


def version_as_of(root: str | Path, moment: dt.datetime) -> int:
    """The newest version committed at or before ``moment`` (aware datetime); DataError when the
    table's first commit is later (or there is no table)."""
    commits = _commits(root)
    before = [int(h["version"]) for h in commits if _commit_time(h) <= moment]
    if not before:
        first = (
            f"its first commit is version {commits[0]['version']} at "
            f"{_commit_time(commits[0]).isoformat()}"
            if commits
            else "there is no table yet"
        )
        raise DataError(
            f"no version committed at or before {moment.isoformat()}: {first}", path=root
        )
    return before[-1]


def _metric(metrics: dict[str, Any], names: tuple[str, ...]) -> int | None:
    for name in names:
        if metrics.get(name) is not None:
            return int(metrics[name])
    return None


def history_table(root: str | Path) -> pa.Table:
    """One row per version, oldest first: when it was committed (UTC), the operation, the rows
    it added, updated and deleted (from the commit's operation metrics; null where the commit
    has none) and the table's row count at that version (from the data files' statistics in the
    log; null where a file has none), and the config hash the writer recorded."""
    from deltalake import DeltaTable

    from neucov import tables

    commits = _commits(root)
    rows = []
    table = None
    for h in commits:
        v = int(h["version"])
        metrics = h.get("operationMetrics") or {}
        total = None
        try:
            if table is None:
                table = DeltaTable(
                    tables.location(root),
                    version=v,
                    storage_options=tables.storage_options(root),
                )
            else:
                table.load_as_version(v)
            counts = pa.table(table.get_add_actions(flatten=True)).column("num_records")
            if counts.null_count == 0:
                total = int(sum(counts.to_pylist()))
        except Exception:  # a version whose log entries are gone (log cleanup): total unknown
            table = None
        rows.append(
            {
                "version": v,
                "timestamp": _commit_time(h),
                "operation": h.get("operation"),
                "added": _metric(metrics, _ADDED),
                "updated": _metric(metrics, _UPDATED),
                "deleted": _metric(metrics, _DELETED),
                "total_rows": total,
                "config_hash": h.get("config_hash"),
            }
        )
    return pa.Table.from_pylist(rows, schema=HISTORY_SCHEMA)
