"""What a user's query may do: one SELECT, no file, bounded memory and time.

`check_read_only` refuses anything but a single SELECT before DuckDB runs it; `lock_down` takes
every file away from a connection (neucov.sql's views read the tables through Arrow, so DuckDB
itself needs none: the tables' ``_delta_log`` and data files, and any other file, are out of a
query's reach), forbids extensions and locks the configuration; `SqlLimits` (the catalog's
``sql:`` section) give it a memory limit, a spill folder and a timeout, which `neucov.sql.run`
enforces with DuckDB's interrupt (DuckDB has no statement timeout).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import duckdb

from neucov.errors import ConfigError, NeucovError
from neucov.tables import is_remote


def check_read_only(sql: str) -> str:
    """The single read statement of `sql`, or a ConfigError saying what was refused.

    Parsed with DuckDB's own parser (`duckdb.extract_statements`), so nothing has run yet. Only
    SELECT (which includes WITH, FROM-first, VALUES, DESCRIBE, SHOW and SUMMARIZE) is accepted;
    a second statement after `;` is refused even when it is a SELECT, so nothing can hide there.
    """
    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise ConfigError(f"SQL error: {exc}") from None
    if not statements:
        raise ConfigError("SQL: empty statement; `neucov sql` runs one SELECT")
    if len(statements) > 1:
        raise ConfigError(
            f"SQL: {len(statements)} statements given; `neucov sql` runs exactly one SELECT "
            f"(refused before running any: {statements[1].query.strip()[:60]!r})"
        )
    kind = statements[0].type.name
    # DuckDB before 2.0 rewrites a bare PRAGMA (`PRAGMA version`) into a SELECT: refused by name.
    if sql.lstrip().upper().startswith("PRAGMA"):
        kind = "PRAGMA"
    if kind != "SELECT":
        raise ConfigError(
            f"SQL: {kind} statements are refused; `neucov sql` is read-only and runs only "
            f"SELECT queries over the table views (got {sql.strip()[:60]!r})"
        )
    return statements[0].query


def lock_down(con: duckdb.DuckDBPyConnection, allowed_dirs=()) -> duckdb.DuckDBPyConnection:
    """Confine `con` to reading the folders `allowed_dirs` (none by default: the views read
    their tables through Arrow, so a query needs no file at all, and the tables' ``_delta_log``
    and data files stay out of reach): no network, no extension install or autoload,
    configuration locked so a later SET cannot undo it. DuckDB's own spill files (its
    temp_directory) are still written.

    Call it after the views are created and the limits set (`apply_limits`).
    """
    dirs = [str(Path(d).resolve()).rstrip("/") + "/" for d in allowed_dirs]
    con.execute("SET allowed_directories = ?", [dirs])
    for statement in (
        "SET enable_external_access = false",
        "SET autoload_known_extensions = false",
        "SET autoinstall_known_extensions = false",
        "SET allow_community_extensions = false",
        "SET lock_configuration = true",
    ):
        con.execute(statement)
    return con


#: The defaults of the catalog's ``sql:`` section.
DEFAULT_TIMEOUT_S = 300.0
DEFAULT_MEMORY_LIMIT = "25%"


@dataclass(frozen=True)
class SqlLimits:
    """What one user query may use. timeout_s: wall-clock seconds (None: no limit);
    memory_limit: DuckDB's (``25%`` of this machine's memory, or ``4GiB``, ``512MB``);
    temp_directory: where DuckDB spills what does not fit (a folder it creates when it first
    spills; None: DuckDB's default, ``.tmp`` of the working directory)."""

    timeout_s: float | None = DEFAULT_TIMEOUT_S
    memory_limit: str = DEFAULT_MEMORY_LIMIT
    temp_directory: str | None = None

    @classmethod
    def from_settings(cls, settings: Mapping | None, source: str = "catalog") -> SqlLimits:
        """From a mapping with keys timeout_s, memory_limit, temp_directory (the catalog's
        ``sql:`` section); ConfigError naming `source` for an unknown key or a bad value."""
        settings = dict(settings or {})
        unknown = set(settings) - {"timeout_s", "memory_limit", "temp_directory"}
        if unknown:
            raise ConfigError(
                f"{source}: sql: unknown key(s) {sorted(unknown)}; expected timeout_s, "
                "memory_limit, temp_directory"
            )
        limits = cls(
            timeout_s=settings.get("timeout_s", DEFAULT_TIMEOUT_S),
            memory_limit=str(settings.get("memory_limit", DEFAULT_MEMORY_LIMIT)),
            temp_directory=settings.get("temp_directory"),
        )
        limits.check(source)
        return limits

    def check(self, source: str = "sql limits") -> None:
        if self.timeout_s is not None and not (
            isinstance(self.timeout_s, int | float) and self.timeout_s > 0
        ):
            raise ConfigError(f"{source}: timeout_s {self.timeout_s!r}: expected seconds > 0")
        memory_limit_setting(self.memory_limit)


def total_memory_bytes() -> int:
    """This machine's memory, or its cgroup's limit when lower (a container's)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            value = Path(path).read_text().strip()
        except OSError:
            continue
        if value.isdigit():
            total = min(total, int(value))
    return total


def memory_limit_setting(spec: str) -> str:
    """DuckDB's memory_limit for `spec`: a percentage of `total_memory_bytes()` becomes MiB;
    a size (``4GiB``, ``512MB``) stays as it is. ConfigError for anything else."""
    text = str(spec).strip()
    if text.endswith("%"):
        try:
            share = float(text[:-1]) / 100
        except ValueError:
            share = -1.0
        if not 0 < share <= 1:
            raise ConfigError(f"memory limit {spec!r}: expected a percentage in (0%, 100%]")
        return f"{max(64, int(total_memory_bytes() * share / 2**20))}MiB"
    if not re.fullmatch(r"\d+(\.\d+)?\s*[KMGT]i?B", text, flags=re.IGNORECASE):
        raise ConfigError(f"memory limit {spec!r}: expected a size such as 4GiB or 512MB, or 25%")
    return text


def apply_limits(con: duckdb.DuckDBPyConnection, limits: SqlLimits) -> duckdb.DuckDBPyConnection:
    """Set `con`'s memory limit and spill folder (before `lock_down`)."""
    con.execute("SET memory_limit = ?", [memory_limit_setting(limits.memory_limit)])
    if limits.temp_directory:
        folder = str(limits.temp_directory)
        if is_remote(folder):  # DuckDB spills to a local disk only
            import tempfile

            folder = str(Path(tempfile.gettempdir()) / f"neucov-sql-spill-{os.getuid()}")
        con.execute("SET temp_directory = ?", [folder])
    return con


class SqlTimeoutError(NeucovError):
    """A query ran past its time limit and was stopped."""


class SqlMemoryError(NeucovError):
    """A query needed more memory than its limit (after spilling what it could)."""
