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


#: Operations that never change the row count (their commits carry no row metrics).
_SAME_ROWS = frozenset(
    {"UPDATE", "OPTIMIZE", "VACUUM START", "VACUUM END", "SET TBLPROPERTIES", "ADD COLUMN",
     "ADD CONSTRAINT", "DROP CONSTRAINT", "ADD FEATURE", "UPDATE TABLE METADATA",
     "UPDATE FIELD METADATA", "CREATE TABLE"}
)  # fmt: skip


def _row_change(h: dict[str, Any]) -> int | None:
    """Rows a commit added minus rows it deleted, from its operation metrics; None when they do
    not say (an operation this does not know, an overwrite)."""
    metrics = h.get("operationMetrics") or {}
    operation = str(h.get("operation", ""))
    mode = str((h.get("operationParameters") or {}).get("mode", "")).lower()
    added, deleted = _metric(metrics, _ADDED), _metric(metrics, _DELETED)
    if operation == "WRITE" and mode == "overwrite":
        return None
    if added is not None or deleted is not None:
        return (added or 0) - (deleted or 0)
    return 0 if operation in _SAME_ROWS else None


def history_table(root: str | Path) -> pa.Table:
    """One row per version, oldest first: when it was committed (UTC), the operation, the rows
    it added, updated and deleted (from the commit's operation metrics; null where the commit
    has none), the table's row count at that version and the config hash the writer recorded.

    The count of the newest version is the sum of its data files' record counts (Delta's file
    statistics); earlier counts step back from it through each commit's added minus deleted
    rows. Where a commit's metrics do not say (or, from version 0, the steps do not come back
    to an empty table) the earlier counts are null rather than guessed."""
    from neucov import tables

    commits = _commits(root)
    current = None
    if commits:
        counts = pa.table(tables.open_table(root).get_add_actions(flatten=True))
        column = (
            counts.column("num_records") if counts.num_rows else pa.chunked_array([], pa.int64())
        )
        current = None if column.null_count else int(sum(column.to_pylist()))
    totals: list[int | None] = [None] * len(commits)
    total = current
    for i in range(len(commits) - 1, -1, -1):
        totals[i] = total
        change = _row_change(commits[i])
        total = None if total is None or change is None else total - change
    if commits and int(commits[0]["version"]) == 0 and total not in (0, None):
        totals = [None] * (len(commits) - 1) + [current]
    rows = []
    for h, total_rows in zip(commits, totals, strict=True):
        metrics = h.get("operationMetrics") or {}
        rows.append(
            {
                "version": int(h["version"]),
                "timestamp": _commit_time(h),
                "operation": h.get("operation"),
                "added": _metric(metrics, _ADDED),
                "updated": _metric(metrics, _UPDATED),
                "deleted": _metric(metrics, _DELETED),
                "total_rows": total_rows,
                "config_hash": h.get("config_hash"),
            }
        )
    return pa.Table.from_pylist(rows, schema=HISTORY_SCHEMA)
