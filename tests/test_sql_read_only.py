"""`neucov sql` is read-only: every escape is refused before DuckDB runs it, the connection reads
only the table roots, and a SELECT still works. Lists print compactly, markdown is not wrapped."""

from pathlib import Path

import duckdb
import pytest
from typer.testing import CliRunner

from neucov.errors import ConfigError
from neucov.flows.cli import _fmt, app
from neucov.sql import check_read_only, open_read_only

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _sql(data_root: Path, query: str, *args: str):
    return runner.invoke(
        app,
        ["--catalog", str(REPO / "data_catalog.yaml"), "--data-root", str(data_root)]
        + ["sql", query, *args],
    )


def _escapes(data_root: Path, outside: Path) -> dict[str, tuple[str, Path | None]]:
    """Statement -> (word the refusal must contain, file that must not appear)."""
    inside = data_root / "tables" / "covariances" / "copied.csv"
    return {
        f"COPY (SELECT 42) TO '{outside / 'out.csv'}'": ("COPY", outside / "out.csv"),
        # Inside a table root the file-system lock would allow it: the statement check refuses.
        f"COPY (SELECT 42) TO '{inside}'": ("COPY", inside),
        "CREATE TABLE t AS SELECT 1 AS a": ("CREATE", None),
        "INSERT INTO covariances SELECT * FROM covariances": ("INSERT", None),
        f"ATTACH '{outside / 'x.duckdb'}' AS x": ("ATTACH", outside / "x.duckdb"),
        "INSTALL httpfs": ("LOAD", None),
        "SET enable_external_access = true": ("SET", None),
        f"SELECT 1; COPY (SELECT 42) TO '{outside / 'second.csv'}'": (
            "2 statements",
            outside / "second.csv",
        ),
        "SELECT 1; SELECT 2": ("2 statements", None),
    }


def test_every_escape_is_refused_before_it_runs(data_root, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    for statement, (word, path) in _escapes(data_root, outside).items():
        result = _sql(data_root, statement)
        assert result.exit_code == 2, (statement, result.output)
        assert word in result.output and "refused" in result.output, (statement, result.output)
        if path is not None:
            assert not path.exists(), statement
    assert not list(outside.iterdir())


def test_reading_a_file_outside_the_tables_is_refused(data_root, tmp_path):
    secret = tmp_path / "secret.csv"
    secret.write_text("a,b\n1,2\n")
    result = _sql(data_root, f"SELECT * FROM read_csv('{secret}')")
    assert result.exit_code == 2, result.output
    assert "Permission Error" in result.output and str(secret) in result.output
    # The same read in a plain DuckDB works: it is the lock-down that refused it.
    assert duckdb.sql(f"SELECT count(*) FROM read_csv('{secret}')").fetchall() == [(1,)]


def test_a_select_still_works_and_lists_are_compact(data_root):
    result = _sql(data_root, "SELECT frame, cov FROM covariances ORDER BY frame")
    assert result.exit_code == 0, result.output
    assert "(n=36)" in result.stdout and "..." in result.stdout
    assert len(max(result.stdout.splitlines(), key=len)) <= 80
    with_cte = _sql(data_root, "WITH c AS (SELECT frame FROM covariances) SELECT max(frame) FROM c")
    assert with_cte.exit_code == 0 and "2" in with_cte.stdout


def test_the_locked_connection_itself_refuses_files_and_settings(data_root, tmp_path):
    """Defence in depth: even a statement that got past the check cannot leave the tables."""
    con = open_read_only({"covariances": data_root / "tables" / "covariances"})
    assert con.sql("SELECT count(*) FROM covariances").fetchall() == [(3,)]
    with pytest.raises(duckdb.PermissionException):
        con.execute(f"COPY (SELECT 1) TO '{tmp_path / 'x.csv'}'")
    with pytest.raises(duckdb.Error, match="lock|configuration"):
        con.execute("SET enable_external_access = true")
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize(
    "sql", ["SELECT 1", "FROM range(3)", "DESCRIBE SELECT 1", "VALUES (1), (2)"]
)
def test_read_statements_pass_the_check(sql):
    assert check_read_only(sql).strip().rstrip(";") == sql


@pytest.mark.parametrize(
    "sql", ["", "   ", "DROP VIEW covariances", "PRAGMA version", "CHECKPOINT"]
)
def test_other_statements_fail_the_check(sql):
    with pytest.raises(ConfigError, match="SQL"):
        check_read_only(sql)


def test_compact_list_format():
    assert _fmt([1.0, 2.0]) == "[1, 2]"
    assert _fmt([float(i) / 3 for i in range(36)]) == "[0, 0.3333, 0.6667, 1, ..., 11.67] (n=36)"


def test_markdown_is_not_hard_wrapped(monkeypatch, capsys):
    from neucov.flows import cli

    line = "| " + " | ".join(f"column {i}" for i in range(20)) + " |"
    cli._print_markdown(line)
    assert capsys.readouterr().out == line + "\n"
