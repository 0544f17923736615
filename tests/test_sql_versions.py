"""`neucov sql` never answers from a table state nobody asked for: a version that does not exist
is an error listing those that do (deltalake's own history is the reference), `--history` lists
each version's time, operation and row counts, `--as-of` picks the version committed at a
moment, and the hashed views show one config hash per sequence unless told otherwise."""

import datetime as dt
import json
from pathlib import Path

import numpy as np
import pytest
from deltalake import DeltaTable
from test_tables_sql import _cov_row
from typer.testing import CliRunner

from neucov import tables
from neucov.flows.cli import app
from neucov.table_versions import describe_versions

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _sql(data_root: Path, *args: str):
    return runner.invoke(
        app,
        ["--catalog", str(REPO / "data_catalog.yaml"), "--data-root", str(data_root), "sql", *args],
    )


def _trial_row(frame: int, trial: int, config_hash: str) -> dict:
    return {
        "frame": frame,
        "trial": trial,
        "xi_init": np.zeros(6),
        "xi_err": np.full(6, 0.01),
        "fitness": 0.9,
        "inlier_rmse": 0.05,
        "iterations": 10,
        "engine": "open3d",
        "config_hash": config_hash,
    }


def _write(root: Path, sequence: str, frames, config_hash: str) -> None:
    covs = [_cov_row(f, np.eye(6) * (f + 1), config_hash=config_hash) for f in frames]
    tables.write(
        root / "tables" / "covariances",
        "covariances",
        tables.to_table("covariances", covs, sequence),
        {"config_hash": config_hash},
    )
    trials = [_trial_row(f, t, config_hash) for f in frames for t in range(2)]
    tables.write(root / "tables" / "trials", "trials", tables.to_table("trials", trials, sequence))


@pytest.fixture
def two_runs(tmp_path) -> Path:
    """Sequence 00 generated with h1 (frames 0-2), then again with h2 (frames 0-1); sequence 01
    with h1 only (frames 5-6)."""
    root = tmp_path / "data"
    _write(root, "00", range(3), "h1")
    _write(root, "01", range(5, 7), "h1")
    _write(root, "00", range(2), "h2")
    return root


def _rows(result) -> list[dict]:
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_a_missing_version_is_an_error_that_lists_the_real_ones(two_runs):
    root = two_runs / "tables" / "covariances"
    real = sorted(h["version"] for h in DeltaTable(str(root)).history())
    assert real == [0, 1, 2, 3]
    result = _sql(two_runs, "SELECT count(*) FROM covariances", "--table-version", "covariances=99")
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "no version 99" in lines[0], result.output
    assert describe_versions(real) in lines[0] and "0-3" in lines[0]
    # An existing version reads as it was: version 1 holds sequence 00's first run only.
    old = _sql(
        two_runs,
        "SELECT count(*) AS n FROM covariances",
        "--table-version",
        "1",
        "--config-hash",
        "all",
        "-f",
        "json",
    )
    assert _rows(old) == [{"n": 3}]


def test_history_rows_match_deltalakes_history(two_runs):
    root = two_runs / "tables" / "covariances"
    result = _sql(two_runs, "--history", "covariances", "-f", "json")
    rows = _rows(result)
    reference = sorted(DeltaTable(str(root)).history(), key=lambda h: h["version"])
    assert [r["version"] for r in rows] == [h["version"] for h in reference]
    assert [r["operation"] for r in rows] == [h["operation"] for h in reference]
    for row, h in zip(rows, reference, strict=True):
        when = dt.datetime.fromtimestamp(h["timestamp"] / 1000, dt.UTC)
        assert dt.datetime.fromisoformat(row["timestamp"]) == when
        # The total at each version, counted by reading the table as it was.
        total = DeltaTable(str(root), version=h["version"]).to_pyarrow_table().num_rows
        assert row["total_rows"] == total
    # What each commit added: nothing at creation, then the rows of each run.
    assert [r["added"] for r in rows] == [0, 3, 2, 2]
    assert [r["config_hash"] for r in rows] == [None, "h1", "h1", "h2"]
    table = _sql(two_runs, "--history", "covariances")
    assert table.exit_code == 0 and "MERGE" in table.stdout
    absent = _sql(two_runs, "--history", "predictions")
    assert absent.exit_code == 2 and "no table" in absent.output


def test_as_of_reads_the_version_committed_at_that_moment(two_runs):
    root = two_runs / "tables" / "covariances"
    history = sorted(DeltaTable(str(root)).history(), key=lambda h: h["version"])
    at = dt.datetime.fromtimestamp(history[1]["timestamp"] / 1000, dt.UTC)
    query = ("SELECT count(*) AS n FROM covariances", "--config-hash", "all", "-f", "json")
    exact = _sql(two_runs, *query, "--as-of", f"covariances={at.isoformat()}")
    assert _rows(exact) == [{"n": 3}]
    later = at + dt.timedelta(days=365)
    assert _rows(_sql(two_runs, *query, "--as-of", later.isoformat())) == [{"n": 7}]
    before = _sql(two_runs, *query, "--as-of", "2000-01-01T00:00:00")
    assert before.exit_code == 2 and "first commit is version 0" in before.output
    both = _sql(two_runs, *query, "--as-of", later.isoformat(), "--table-version", "1")
    assert both.exit_code == 2 and "not both" in both.output
    bad = _sql(two_runs, *query, "--as-of", "yesterday")
    assert bad.exit_code == 2 and "not a timestamp" in bad.output


def test_views_show_the_latest_config_hash_of_each_sequence(two_runs):
    query = "SELECT sequence, config_hash, count(*) AS n FROM covariances GROUP BY ALL ORDER BY ALL"
    latest = _sql(two_runs, query, "-f", "json")
    # 00 was regenerated with h2 (2 frames); 01 only ever had h1 (2 frames).
    assert _rows(latest) == [
        {"sequence": "00", "config_hash": "h2", "n": 2},
        {"sequence": "01", "config_hash": "h1", "n": 2},
    ]
    assert "h2 (sequences 00)" in latest.stderr and "h1 (sequences 01)" in latest.stderr
    trials = _sql(
        two_runs,
        "SELECT sequence, config_hash, count(*) AS n FROM trials GROUP BY ALL ORDER BY ALL",
        "-f",
        "json",
    )
    assert _rows(trials) == [
        {"sequence": "00", "config_hash": "h2", "n": 4},
        {"sequence": "01", "config_hash": "h1", "n": 4},
    ]
    one = _sql(two_runs, query, "--config-hash", "h1", "-f", "json")
    assert _rows(one) == [
        {"sequence": "00", "config_hash": "h1", "n": 3},
        {"sequence": "01", "config_hash": "h1", "n": 2},
    ]
    assert "config hash h1 only" in one.stderr
    every = _sql(two_runs, query, "--config-hash", "all", "-f", "json")
    assert sum(r["n"] for r in _rows(every)) == 7
    unknown = _sql(two_runs, query, "--config-hash", "h9")
    assert unknown.exit_code == 2 and "h1, h2" in unknown.output
