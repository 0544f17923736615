"""`neucov sql` within bounds: a query past its time limit is stopped (a cross join, by
DuckDB's interrupt), memory is capped, spill files go under the data root, no file (a table's
`_delta_log` included) is readable by a query, `-o` never writes into a table, values print
literally, a damaged table fails by name, and a data root without tables gets no folders."""

import os
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from neucov.flows.catalog import Catalog
from neucov.flows.cli import app
from neucov.sql import (
    SqlLimits,
    SqlTimeoutError,
    open_read_only,
    run,
    total_memory_bytes,
)

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()
# Four billion pairs through a nested-loop join: minutes, unless stopped.
CROSS_JOIN = (
    "SELECT count(*) FROM covariances c, range(200000) a(i), range(20000) b(j) "
    "WHERE (a.i * 7 + b.j * 13 + c.frame) % 1000003 = 5"
)


def _sql(data_root: Path, *args: str, catalog: Path = REPO / "data_catalog.yaml"):
    return runner.invoke(
        app, ["--catalog", str(catalog), "--data-root", str(data_root), "sql", *args]
    )


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def test_a_cross_join_is_stopped_within_seconds_of_the_limit(data_root):
    con = open_read_only({"covariances": data_root / "tables" / "covariances"})
    start = time.monotonic()
    with pytest.raises(SqlTimeoutError, match="time limit of 1 s"):
        run(con, CROSS_JOIN, timeout_s=1.0)
    elapsed = time.monotonic() - start
    assert 1.0 <= elapsed < 4.0, elapsed
    # The connection is usable afterwards, and a quick query under a limit is unaffected.
    assert run(con, "SELECT count(*) AS n FROM covariances", timeout_s=5)["n"].to_pylist() == [3]

    start = time.monotonic()
    result = _sql(data_root, CROSS_JOIN, "--timeout-s", "1")
    assert result.exit_code == 2, result.output
    assert _lines(result.output) == [
        "error: the query ran past its time limit of 1 s and was stopped (raise it with "
        "--timeout-s, or the catalog's sql: timeout_s)"
    ]
    assert time.monotonic() - start < 6.0


def test_the_catalog_sets_the_default_limits(data_root, tmp_path):
    raw = yaml.safe_load((REPO / "data_catalog.yaml").read_text())
    defaults = SqlLimits.from_settings(
        Catalog.load(REPO / "data_catalog.yaml", data_root).sql_settings
    )
    assert defaults.temp_directory == f"{data_root.resolve()}/sql_spill"
    assert defaults.memory_limit == "25%" and defaults.timeout_s == 300
    raw["sql"] = {"timeout_s": 1, "memory_limit": "1GiB"}
    catalog = tmp_path / "catalog.yaml"
    catalog.write_text(yaml.safe_dump(raw))
    result = _sql(data_root, CROSS_JOIN, catalog=catalog)
    assert result.exit_code == 2 and "time limit of 1 s" in result.output
    raw["sql"] = {"timeout": 1}
    catalog.write_text(yaml.safe_dump(raw))
    bad = _sql(data_root, "SELECT 1", catalog=catalog)
    assert bad.exit_code == 2 and "unknown key(s) ['timeout']" in bad.output


def test_memory_limit_and_spill_folder_are_set(data_root, tmp_path):
    roots = {"covariances": data_root / "tables" / "covariances"}
    con = open_read_only(roots, limits=SqlLimits(temp_directory=str(tmp_path / "spill")))
    [(limit, folder)] = con.sql(
        "SELECT current_setting('memory_limit'), current_setting('temp_directory')"
    ).fetchall()
    value, unit = limit.split()
    scale = {"MiB": 2**20, "GiB": 2**30}[unit]
    assert float(value) * scale == pytest.approx(
        total_memory_bytes() / 4, abs=0.1 * scale
    )  # shown to 0.1
    assert Path(folder) == tmp_path / "spill" and not (tmp_path / "spill").exists()
    con = open_read_only(roots, limits=SqlLimits(memory_limit="1GiB"))
    assert con.sql("SELECT current_setting('memory_limit')").fetchall() == [("1.0 GiB",)]
    bad = _sql(data_root, "SELECT 1", "--memory-limit", "lots")
    assert bad.exit_code == 2 and "memory limit 'lots'" in bad.output


def test_table_internals_are_not_readable_by_a_query(data_root):
    root = data_root / "tables" / "covariances"
    log = next((root / "_delta_log").glob("*.json"))
    data = next(root.glob("sequence=00/*.parquet"))
    for query in (
        f"SELECT * FROM read_json_auto('{root}/_delta_log/*.json')",
        f"SELECT * FROM read_text('{log}')",
        f"SELECT * FROM read_parquet('{data}')",
        f"SELECT * FROM glob('{root}/**')",
    ):
        result = _sql(data_root, query)
        assert result.exit_code == 2, (query, result.output)
        assert "Permission Error" in result.output, (query, result.output)
        assert "pid" not in result.stdout and "host" not in result.stdout


def test_output_into_a_table_folder_is_refused(data_root, tmp_path):
    root = data_root / "tables" / "covariances"
    before = sorted(p.name for p in (root / "_delta_log").iterdir())
    for target in (root / "_delta_log" / "00000000000000000099.json", root / "x.csv"):
        result = _sql(data_root, "SELECT 1 AS a", "-f", "csv", "-o", str(target))
        assert result.exit_code == 2, result.output
        assert _lines(result.output)[0].startswith("error: --output") and "table" in result.output
        assert not target.exists()
    assert sorted(p.name for p in (root / "_delta_log").iterdir()) == before
    trials = data_root / "tables" / "trials" / "x.parquet"  # a table not written yet
    result = _sql(data_root, "SELECT 1 AS a", "-f", "parquet", "-o", str(trials))
    assert result.exit_code == 2 and not trials.exists()
    missing = _sql(data_root, "SELECT 1 AS a", "-f", "csv", "-o", "/nonexistent/d/x.csv")
    assert missing.exit_code == 2
    assert _lines(missing.output) == [
        "error: --output /nonexistent/d/x.csv: folder /nonexistent/d does not exist"
    ]
    fine = tmp_path / "out.csv"
    assert _sql(data_root, "SELECT 1 AS a", "-f", "csv", "-o", str(fine)).exit_code == 0
    assert fine.read_text() == "a\n1\n"


def test_values_and_names_print_literally(data_root):
    result = _sql(data_root, """SELECT '[/x]' AS "[b]c", 'a[i]b' AS b, '[red]r[/red]' AS r""")
    assert result.exit_code == 0, result.output
    for text in ("[/x]", "[b]c", "a[i]b", "[red]r[/red]"):
        assert text in result.stdout
    error = _sql(data_root, """SELECT "[/x]" FROM covariances""")
    assert error.exit_code == 2 and "[/x]" in error.output and "Traceback" not in error.output


def test_a_damaged_log_fails_by_name_in_one_line(data_root, monkeypatch):
    monkeypatch.setenv("RUST_BACKTRACE", "1")
    log = data_root / "tables" / "covariances" / "_delta_log" / "00000000000000000001.json"
    log.write_text("garbage{")
    result = _sql(data_root, "SELECT count(*) FROM covariances")
    assert result.exit_code == 2, result.output
    (line,) = _lines(result.output)
    assert line.startswith("error: table covariances cannot be read:") and "Json" in line
    # A query that does not read it still runs, and says which table is unreadable.
    other = _sql(data_root, "SELECT count(*) AS n FROM failures", "-f", "csv")
    assert other.exit_code == 0 and other.stdout == "n\n0\n"
    assert "warning: table covariances cannot be read" in other.stderr
    info = runner.invoke(
        app,
        ["--catalog", str(REPO / "data_catalog.yaml"), "--data-root", str(data_root)]
        + ["info", "covariances"],
    )
    assert info.exit_code == 2
    assert _lines(info.output)[0].startswith("error: table covariances cannot be read:")


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_a_data_root_without_tables_gets_no_folders(tmp_path):
    root = tmp_path / "empty"
    root.mkdir()
    if os.geteuid() != 0:
        root.chmod(0o555)
    invoke = ["--catalog", str(REPO / "data_catalog.yaml"), "--data-root", str(root)]
    result = runner.invoke(app, [*invoke, "sql", "SELECT count(*) AS n FROM covariances"])
    assert result.exit_code == 0, result.output
    assert "not written yet (empty): covariances" in result.stderr
    for name in ("covariances", "trials"):
        info = runner.invoke(app, [*invoke, "info", name])
        assert info.exit_code == 0, info.output
        assert f"{name}: no table at" in info.stdout and "absent" in info.stdout
    history = runner.invoke(app, [*invoke, "sql", "--history", "covariances"])
    assert history.exit_code == 2 and "no table" in history.output
    assert _tree(root) == []


def test_a_query_past_the_memory_limit_spills_into_the_folder_given(tmp_path):
    """With 48 MiB, a DISTINCT over 2 million 64-character strings (about 200 MB) spills: its
    files appear in the folder while it runs (the lock-down leaves DuckDB its own spill files),
    and the folder is gone when the connection closes."""
    import threading

    spill = tmp_path / "sql_spill"
    con = open_read_only({}, limits=SqlLimits(memory_limit="48MiB", temp_directory=str(spill)))
    seen: set[str] = set()
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            if spill.is_dir():
                seen.update(p.name for p in spill.iterdir())
            time.sleep(0.01)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        result = run(
            con,
            "SELECT count(*) AS n FROM (SELECT DISTINCT md5(i::VARCHAR) || md5((i + 1)::VARCHAR)"
            " FROM range(2000000) t(i))",
            timeout_s=120,
        )
    finally:
        done.set()
        watcher.join()
    assert result["n"].to_pylist() == [2000000]
    assert any(name.endswith(".tmp") for name in seen), seen
    con.close()
    assert not spill.exists()
