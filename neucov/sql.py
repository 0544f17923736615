"""SQL over the covariance tables with DuckDB.

`connect(tables)` opens an in-memory DuckDB with one read-only view per table (the names of
neucov.tables.SCHEMAS), reading the Delta tables (at a chosen version if asked); list columns are
cast back to fixed arrays (cov -> DOUBLE[36]). A table without data yet is an empty view with the
right columns, so queries never fail for lack of data.

Macros (indices are 0-based, axes in the paper's order x, y, z, roll, pitch, yaw):

    cov_at(c, i, j)     element (i, j) of a row-major 6x6 covariance
    cov_el(c, 'x', 'yaw')   the same by axis name
    axis_index('yaw')   5
    cov_diag(c)         the 6 variances
    cov_trace(c)        their sum
    cov_std(c, i)       standard deviation along axis i (metres or radians)
    cov_std_axes(c)     the 6 standard deviations
    cov_matrix(c)       the 6x6 matrix as a list of 6 rows

Config hashes: covariances, trials, failures and configs rows carry the hash of the
configuration that produced them, and a sequence generated twice holds two. ``config_hash=LATEST``
restricts those views to the newest hash of each sequence (the hash of its newest covariances or
failures row), a hash to that hash, None (``ALL``) shows every row; ``shown_config_hashes(con)``
says what the views show.

A table whose log or data cannot be read is a view that raises (``table NAME cannot be read:
...``) when a query reads it, never an empty result; ``connection_errors(con)`` names them.

User SQL (`neucov sql`) goes through `open_read_only` and `run`: the checks, the lock-down and
the limits of `neucov.sql_guard`.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import pyarrow as pa

from neucov import tables as tbl
from neucov.errors import ConfigError, DataError
from neucov.sql_guard import (  # noqa: F401 (the names user SQL is checked and bounded with)
    DEFAULT_MEMORY_LIMIT,
    DEFAULT_TIMEOUT_S,
    SqlLimits,
    SqlMemoryError,
    SqlTimeoutError,
    apply_limits,
    check_read_only,
    lock_down,
    memory_limit_setting,
    total_memory_bytes,
)
from neucov.tables import ARRAY_COLUMNS

AXES = ("x", "y", "z", "roll", "pitch", "yaw")

MACROS = [
    "CREATE MACRO cov_at(c, i, j) AS c[i * 6 + j + 1]",
    "CREATE MACRO axis_index(a) AS CASE lower(a) "
    + " ".join(f"WHEN '{a}' THEN {i}" for i, a in enumerate(AXES))
    + " END",
    "CREATE MACRO cov_el(c, a, b) AS cov_at(c, axis_index(a), axis_index(b))",
    "CREATE MACRO cov_diag(c) AS list_transform(range(6), lambda i: c[i * 7 + 1])",
    "CREATE MACRO cov_trace(c) AS list_sum(cov_diag(c))",
    "CREATE MACRO cov_std(c, i) AS sqrt(greatest(cov_at(c, i, i), 0))",
    "CREATE MACRO cov_std_axes(c) AS list_transform(cov_diag(c), lambda v: sqrt(greatest(v, 0)))",
    "CREATE MACRO cov_matrix(c) AS "
    "list_transform(range(6), lambda i: list_transform(range(6), lambda j: c[i * 6 + j + 1]))",
]


#: ``config_hash=`` values: every row, or the newest hash of each sequence.
ALL = "all"
LATEST = "latest"

#: Tables whose config_hash is the generation's result hash (restricted together).
HASHED_TABLES = ("covariances", "trials", "failures", "configs")
#: Tables whose rows carry a created_at that dates a sequence's runs.
_DATED = ("covariances", "failures")


@dataclass(frozen=True)
class ShownConfigHashes:
    """What the hashed views (HASHED_TABLES) of a connection show.

    mode: ALL, LATEST or the hash asked for; by_sequence: the hash shown per sequence (empty for
    ALL); present: every hash the covariances, failures and configs tables hold."""

    mode: str
    by_sequence: dict[str, str] = field(default_factory=dict)
    present: tuple[str, ...] = ()

    def describe(self) -> str:
        """One line for the user: which hash(es) the views show."""
        if self.mode == ALL:
            return "views show the rows of every config hash (--config-hash all)"
        hashes = sorted(set(self.by_sequence.values()))
        if not hashes:
            return "views show no rows: the tables hold no config hash yet"
        views = ", ".join(HASHED_TABLES)
        if self.mode == LATEST:
            per = "; ".join(
                f"{h} (sequences {', '.join(s for s, x in self.by_sequence.items() if x == h)})"
                for h in hashes
            )
            others = len(self.present) - len(hashes)
            tail = (
                f"; {others} older hash(es) hidden, --config-hash all shows them" if others else ""
            )
            return f"{views} show the latest config hash of each sequence: {per}{tail}"
        return f"{views} show config hash {self.mode} only"


def connect(
    tables: Mapping[str, str | Path],
    versions: Mapping[str, int] | None = None,
    *,
    config_hash: str | None = None,
) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with a view per table and the macros above.

    Each view reads its Delta table through an Arrow dataset (no DuckDB extension needed, local
    folders and object stores alike), at the version `versions` names for it, else the newest.
    A table that does not exist yet is an empty view with the right columns. A table that cannot
    be opened (damaged log, missing version) is a view that raises ``table NAME cannot be read:
    WHY`` when a query reads it; ``connection_errors(con)`` keeps why, so one damaged table never
    blocks queries over the others and never reads as empty.

    config_hash: None or ALL (every row), LATEST (the newest hash of each sequence) or a hash;
    see ``shown_config_hashes(con)``. A hash no table holds is a ConfigError listing those held.
    """
    con = duckdb.connect(":memory:")
    for sql in MACROS:
        con.execute(sql)
    errors: dict[str, str] = {}
    sources = {}
    for name, root in tables.items():
        try:
            sources[name] = tbl.dataset(root, name, (versions or {}).get(name))
        except DataError as exc:
            errors[name] = str(exc)
            sources[name] = tbl.empty_dataset(name)
        con.register(f"_src_{name}", sources[name])
    shown = _choose_hashes(con, tables, sources, errors, config_hash or ALL)
    if shown.mode != ALL:
        con.register(
            "_shown_config_hashes",
            pa.table(
                {
                    "sequence": pa.array(list(shown.by_sequence), pa.string()),
                    "config_hash": pa.array(list(shown.by_sequence.values()), pa.string()),
                }
            ),
        )
    for name, source in sources.items():
        # A table written before a release added an array column lacks it: the view shows it
        # as NULL, so every query sees the same columns whatever release wrote the table.
        present = set(source.schema.names)
        arrays = ARRAY_COLUMNS.get(name, {})
        casts = ", ".join(f"{c}::DOUBLE[{n}] AS {c}" for c, n in arrays.items() if c in present)
        added = "".join(
            f", NULL::DOUBLE[{n}] AS {c}" for c, n in arrays.items() if c not in present
        )
        replace = f" REPLACE ({casts})" if casts else ""
        body = f"SELECT *{replace}{added} FROM _src_{name}{_hash_filter(name, shown, present)}"
        if name in errors:
            # One row whose every column and whose filter raise when evaluated: any query that
            # reads the view fails naming why, whatever columns or filters it has (a filter
            # pushed into a branch of NULL columns would fold to false and skip it).
            con.execute(f"CREATE VIEW _ok_{name} AS {body}")
            why = _quote(f"table {name} cannot be read: {errors[name]}")
            columns = con.execute(f"DESCRIBE _ok_{name}").fetchall()
            raising = ", ".join(f'error({why})::{kind} AS "{col}"' for col, kind, *_ in columns)
            body = (
                f"SELECT * FROM _ok_{name} UNION ALL "
                f"SELECT {raising} FROM range(1) WHERE error({why}) IS NULL"
            )
        con.execute(f"CREATE VIEW {name} AS {body}")
    _META[id(con)] = (errors, shown)
    return con


def _quote(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _hash_filter(name: str, shown: ShownConfigHashes, columns: set[str]) -> str:
    if shown.mode == ALL or name not in HASHED_TABLES or "config_hash" not in columns:
        return ""
    hashes = set(shown.by_sequence.values())
    if len(hashes) <= 1:
        # One hash for every sequence (the usual case): a plain filter the scan can push down.
        return f" WHERE config_hash = {_quote(next(iter(hashes)) if hashes else '')}"
    if "sequence" not in columns:
        return " WHERE config_hash IN (SELECT config_hash FROM _shown_config_hashes)"
    return " SEMI JOIN _shown_config_hashes USING (sequence, config_hash)"


def _choose_hashes(con, tables, sources, errors, mode: str) -> ShownConfigHashes:
    if mode == ALL:
        return ShownConfigHashes(ALL)
    readable = [n for n in (*_DATED, "configs") if n in sources and n not in errors]
    try:
        return _chosen(con, sources, errors, mode, readable)
    except duckdb.Error as exc:  # a damaged data file: name the table and the file
        name = next((n for n in readable if f"_src_{n}'" in str(exc)), readable[0])
        raise DataError(
            f"table {name} cannot be read: {tbl.describe_read_error(tables[name], exc)}"
        ) from None


def _chosen(con, sources, errors, mode, readable) -> ShownConfigHashes:
    parts = [f"SELECT DISTINCT config_hash FROM _src_{n}" for n in readable]
    present = tuple(
        sorted(
            h
            for (h,) in (con.sql(" UNION ".join(parts)).fetchall() if parts else [])
            if h is not None
        )
    )
    if mode == LATEST:
        dated = [
            f"SELECT sequence, config_hash, created_at FROM _src_{n}"
            for n in _DATED
            if n in sources and n not in errors
        ]
        rows = (
            con.sql(
                "SELECT sequence, arg_max(config_hash, created_at) FROM ("
                + " UNION ALL ".join(dated)
                + ") WHERE config_hash IS NOT NULL GROUP BY sequence ORDER BY sequence"
            ).fetchall()
            if dated
            else []
        )
        return ShownConfigHashes(LATEST, dict(rows), present)
    if mode not in present:
        raise ConfigError(
            f"--config-hash {mode!r}: no covariances, failures or configs row has it; the tables "
            f"hold {', '.join(present) if present else 'no config hash yet'} (or use "
            f"'{LATEST}' or '{ALL}')"
        )
    sequences = set()
    for n in _DATED:
        if n in sources and n not in errors:
            sequences |= {
                s
                for (s,) in con.execute(
                    f"SELECT DISTINCT sequence FROM _src_{n} WHERE config_hash = ?", [mode]
                ).fetchall()
            }
    return ShownConfigHashes(mode, {s: mode for s in sorted(sequences)}, present)


_META: dict[int, tuple[dict[str, str], ShownConfigHashes]] = {}


def connection_errors(con: duckdb.DuckDBPyConnection) -> dict[str, str]:
    """Tables that could not be opened when `con` was made, with why."""
    return dict(_META.get(id(con), ({}, None))[0])


def shown_config_hashes(con: duckdb.DuckDBPyConnection) -> ShownConfigHashes:
    """Which config hash(es) the hashed views of `con` show."""
    return _META.get(id(con), ({}, ShownConfigHashes(ALL)))[1]


def unreadable_table(con: duckdb.DuckDBPyConnection, exc: BaseException) -> str | None:
    """The name of the damaged table whose view raised `exc`, else None."""
    for name in connection_errors(con):
        if f"table {name} cannot be read:" in str(exc):
            return name
    return None


def run(con: duckdb.DuckDBPyConnection, sql: str, timeout_s: float | None = None) -> pa.Table:
    """Run one statement and return its rows; past `timeout_s` seconds DuckDB is interrupted
    (DuckDB has no statement timeout) and SqlTimeoutError says so. An error from a damaged
    table's view becomes a DataError naming the table."""
    fired = threading.Event()

    def stop() -> None:
        fired.set()
        con.interrupt()

    timer = threading.Timer(timeout_s, stop) if timeout_s else None
    if timer is not None:
        timer.daemon = True
        timer.start()
    try:
        return con.sql(sql).to_arrow_table()
    except duckdb.InterruptException:
        if fired.is_set():
            raise SqlTimeoutError(
                f"the query ran past its time limit of {timeout_s:g} s and was stopped "
                "(raise it with --timeout-s, or the catalog's sql: timeout_s)"
            ) from None
        raise
    except duckdb.OutOfMemoryException as exc:
        limit = con.execute("SELECT current_setting('memory_limit')").fetchall()[0][0]
        raise SqlMemoryError(
            f"the query needs more memory than its limit of {limit} "
            f"(raise it with --memory-limit, or the catalog's sql: memory_limit): "
            f"{str(exc).splitlines()[0]}"
        ) from None
    except duckdb.Error as exc:
        name = unreadable_table(con, exc)
        if name is not None:
            raise DataError(
                f"table {name} cannot be read: {connection_errors(con)[name]}"
            ) from None
        raise
    finally:
        if timer is not None:
            timer.cancel()


def open_read_only(
    tables: Mapping[str, str | Path],
    versions: Mapping[str, int] | None = None,
    *,
    config_hash: str | None = None,
    limits: SqlLimits | None = None,
) -> duckdb.DuckDBPyConnection:
    """`connect(tables, versions, config_hash=...)` with `limits` applied (memory, spill
    folder) and locked down (`lock_down`): the connection for user SQL."""
    con = connect(tables, versions, config_hash=config_hash)
    apply_limits(con, limits or SqlLimits())
    return lock_down(con)


def query(con: duckdb.DuckDBPyConnection, sql: str, timeout_s: float | None = None) -> pa.Table:
    """Run one read-only statement (see `check_read_only`) and return its rows."""
    return run(con, check_read_only(sql), timeout_s)


def table_summary(con, name: str, root: str | Path):
    """Rows per sequence of table ``name`` at ``root`` (and its number of config hashes), as an
    Arrow table.

    Raises DataError naming the damaged data file when a file cannot be read."""
    from neucov.errors import DataError

    extra = (
        ", count(DISTINCT config_hash) AS config_hashes"
        if "config_hash" in tbl.SCHEMAS[name].names and name != "configs"
        else ""
    )
    group = "sequence" if name not in tbl.UNPARTITIONED else "'-' AS sequence"
    try:
        return con.sql(
            f"SELECT {group}, count(*) AS rows{extra} FROM {name} GROUP BY ALL ORDER BY 1"
        ).to_arrow_table()
    except Exception as exc:  # a damaged data file: name it
        raise DataError(tbl.describe_read_error(root, exc)) from exc
