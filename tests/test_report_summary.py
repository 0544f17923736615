"""Table 3 over repeated runs: each strategy's mean and 95% interval against scipy.stats, and
the summary carried by the kf_results rows and the MLflow metric names."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from neucov import tables
from neucov.evaluation import run_summary, summary_markdown
from neucov.evaluation.report import _summary_columns
from neucov.flows.tracking import metric_items


def _row(strategy, ade, nees=math.nan, seq="05", seed=0):
    return {"strategy": strategy, "ade_m": ade, "fde_m": 2 * ade, "nees_mean": nees,
            "nees_lower": 5.0, "nees_upper": 7.0, "skipped_reason": None, "sequence": seq,
            "seed": seed}  # fmt: skip


def test_mean_and_interval_match_scipy_t_interval():
    ade = {"icp_only": [0.015, 0.016, 0.017, 0.019], "oracle": [0.005, 0.006, 0.011, 0.004]}
    rows = [_row(s, a, nees=6.0 if s == "oracle" else math.nan, seq=f"0{i}")
            for s, v in ade.items() for i, a in enumerate(v)]  # fmt: skip
    rows.append({**_row("oracle", 1.0), "skipped_reason": "no rows"})  # skipped: not counted
    summary = run_summary(rows)
    for s, v in ade.items():
        lo, hi = stats.t.interval(0.95, len(v) - 1, loc=np.mean(v), scale=stats.sem(v))
        mean, got_lo, got_hi = summary[s]["ade_m"]
        assert summary[s]["n_runs"] == 4
        assert mean == pytest.approx(np.mean(v)) and got_lo == pytest.approx(lo)
        assert got_hi == pytest.approx(hi)
    assert summary["oracle"]["nees_runs_inside"] == (4, 4)
    assert list(summary) == ["icp_only", "oracle"]
    text = summary_markdown(summary)
    own_map = "Oracle, knows the filter's own map error"
    assert f"| {own_map} | 4 | {np.mean(ade['oracle']):.4f} [" in text
    # One run: no interval, the mean alone.
    single = run_summary([_row("icp_only", 0.02)])
    assert math.isnan(single["icp_only"]["ade_m"][1])


def test_rows_and_metrics_carry_the_summary():
    rows = [_row("oracle", a, seq=s) for s, a in (("05", 0.005), ("06", 0.007))]
    summary = run_summary(rows)
    full = {f.name: None for f in tables.SCHEMAS["kf_results"]}
    cols = _summary_columns(summary["oracle"])
    assert cols["n_runs"] == 2 and cols["ade_mean_runs_m"] == pytest.approx(0.006)
    row = {**full, **{k: v for k, v in rows[0].items() if k != "sequence"}, **cols,
           "regime": "deployment", "seed": 0}  # fmt: skip
    assert tables.to_table("kf_results", [row]).num_rows == 1
    metrics = metric_items([{**rows[0], **cols}, {**rows[1], **cols, "seed": 3}])
    assert metrics["runs.oracle.ade_mean_runs_m"] == pytest.approx(0.006)
    assert "06.s3.oracle.ade_m" in metrics and "05.oracle.ade_m" in metrics
