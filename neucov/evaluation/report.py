"""kf_results rows and the paper's Table 3 as markdown.

A row per (sequence, strategy) in the kf_results schema (neucov.tables); a strategy that could
not run has a row too, with NaN metrics and its `skipped_reason`.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from neucov.config import stable_hash
from neucov.evaluation.sequence import SequenceEvaluation
from neucov.evaluation.strategies import FLOOR_ROW_PREFIX, canonical, strategy_label
from neucov.evaluation.strategies import LABELS as STRATEGY_LABELS

#: The labels of strategies: one mapping, neucov.evaluation.strategies'.
LABELS = STRATEGY_LABELS
#: The paper's Table 3 (ADE, FDE in metres) on its one sequence.
PAPER = {
    "icp_only": (0.05609, 0.05321),
    "fixed": (0.02998, 0.04127),
    "predicted": (0.02097, 0.02072),
}


def label(strategy: str) -> str:
    """The table label of a strategy (floor-sensitivity rows: ``oracle_own_map_floor_x<f>``;
    names of tables written before the oracle's rename are read as today's)."""
    return strategy_label(canonical(strategy))


def _rank(strategy: str) -> tuple[int, float, str]:
    """Sort key: the order of LABELS (floor-sensitivity rows after the oracles, by factor),
    unknown names last, by name."""
    strategy = canonical(strategy)
    names = list(LABELS)
    if strategy in names:
        return (names.index(strategy), 0.0, strategy)
    if strategy.startswith(FLOOR_ROW_PREFIX):
        try:
            factor = float(strategy[len(FLOOR_ROW_PREFIX) :])
        except ValueError:
            factor = math.inf
        return (names.index("oracle_other_draws"), factor, strategy)
    return (len(names), 0.0, strategy)


def mean_interval(values: Sequence[float]) -> tuple[float, float, float]:
    """(mean, low, high): the mean and its 95% Student-t interval; NaN bounds for one value,
    all NaN for none."""
    from scipy import stats

    x = [float(v) for v in values]
    n = len(x)
    mean = sum(x) / n if n else math.nan
    half = math.nan
    if n > 1:
        sd = math.sqrt(sum((v - mean) ** 2 for v in x) / (n - 1))
        half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return mean, mean - half, mean + half


def run_summary(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per strategy, over the runs (sequences x seeds) in `rows` that ran: the number of runs,
    mean ADE and FDE with 95% Student-t intervals, mean NEES and the fraction of runs whose mean
    NEES lies inside its chi-square bounds. Intervals are NaN with a single run."""
    out: dict[str, dict[str, Any]] = {}
    for strategy in sorted({r["strategy"] for r in rows}, key=_rank):
        runs = [r for r in rows if r["strategy"] == strategy and r.get("skipped_reason") is None]
        runs = [r for r in runs if math.isfinite(r["ade_m"])]
        if not runs:
            continue
        entry: dict[str, Any] = {"n_runs": len(runs)}
        for key in ("ade_m", "fde_m", "nees_mean"):
            entry[key] = mean_interval([float(r[key]) for r in runs if math.isfinite(r[key])])
        inside = [
            r["nees_lower"] <= r["nees_mean"] <= r["nees_upper"]
            for r in runs
            if math.isfinite(r["nees_mean"])
        ]
        entry["nees_runs_inside"] = (sum(inside), len(inside))
        out[strategy] = entry
    return out


def summary_markdown(summary: Mapping[str, Mapping[str, Any]]) -> str:
    """Table 3 over repeated runs: each strategy's mean and 95% interval."""

    def ci(v: tuple[float, float, float], fmt: str = ".4f") -> str:
        mean, lo, hi = v
        if not math.isfinite(mean):
            return "-"
        if not math.isfinite(lo):
            return format(mean, fmt)
        return f"{mean:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"

    lines = [
        "| strategy | runs | ADE mean [95% CI] (m) | FDE mean [95% CI] (m) | NEES mean [95% CI] "
        "| runs with NEES inside bounds |",
        "|---|---|---|---|---|---|",
    ]
    for strategy, e in summary.items():
        k, n = e["nees_runs_inside"]
        lines.append(
            f"| {label(strategy)} | {e['n_runs']} | {ci(e['ade_m'])} | {ci(e['fde_m'])} "
            f"| {ci(e['nees_mean'], '.2f')} | {f'{k}/{n}' if n else '-'} |"
        )
    return "\n".join(lines)


def evaluation_hash(parts: Mapping[str, Any]) -> str:
    """16 hex digits over everything that changes the evaluation's numbers (settings, frames,
    covariance config hash, model URI)."""
    return stable_hash(dict(parts))


def kf_rows(
    evaluation: SequenceEvaluation,
    config_hash: str,
    model_uri: str | None = None,
    summary: Mapping[str, Mapping[str, Any]] | None = None,
    regime: str | None = None,
) -> list[dict[str, Any]]:
    """kf_results rows (without the sequence, which is the partition), one per strategy.

    The NEES and NIS columns are NaN for ICP only, which claims no covariance, and every metric is
    NaN for a skipped strategy, whose row says why in `skipped_reason`. With a `summary`
    (:func:`run_summary` of all runs) every row also carries its strategy's number of runs,
    mean ADE and 95% interval.
    """
    now = dt.datetime.now(dt.UTC)
    nan = math.nan
    rows = []
    for r in evaluation.results:
        ran = r.skipped is None
        rows.append(
            {
                "strategy": r.strategy,
                "ade_m": r.ade_m if ran else nan,
                "fde_m": r.fde_m if ran else nan,
                "nees_mean": r.nees.mean_nees if ran and r.nees else nan,
                "nees_lower": r.nees.lower if ran and r.nees else nan,
                "nees_upper": r.nees.upper if ran and r.nees else nan,
                "nees_frac_inside": r.nees.fraction_inside if ran and r.nees else nan,
                "nis_mean": r.nis.mean_nees if ran and r.nis else nan,
                "nis_lower": r.nis.lower if ran and r.nis else nan,
                "nis_upper": r.nis.upper if ran and r.nis else nan,
                "n_frames": len(evaluation.frames),
                "n_measured": int(evaluation.measured.sum()),
                "imu_source": evaluation.imu_source,
                "extrinsic_source": evaluation.extrinsic_source,
                "measurement_mode": evaluation.measurement_mode,
                "skipped_reason": r.skipped,
                "model_uri": model_uri if r.strategy == "predicted" else None,
                "config_hash": config_hash,
                "created_at": now,
                "seed": int(evaluation.seed),
                "regime": regime,
                **_summary_columns((summary or {}).get(r.strategy)),
            }
        )
    return rows


def _summary_columns(entry: Mapping[str, Any] | None) -> dict[str, Any]:
    if not entry:
        return {"n_runs": 0, "ade_mean_runs_m": math.nan, "ade_ci95_low_m": math.nan,
                "ade_ci95_high_m": math.nan}  # fmt: skip
    mean, lo, hi = entry["ade_m"]
    return {"n_runs": entry["n_runs"], "ade_mean_runs_m": mean, "ade_ci95_low_m": lo,
            "ade_ci95_high_m": hi}  # fmt: skip


def seed_tag(row: Mapping[str, Any]) -> str:
    return f" (seed {row['seed']})" if row.get("seed") else ""


def _num(x: Any, fmt: str = ".5f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def table_markdown(rows: Sequence[Mapping[str, Any]], notes: Sequence[str] = ()) -> str:
    """The paper's Table 3 as markdown from kf_results rows: ADE, FDE (m), NEES (and NIS).

    Parameters
    ----------
    rows : kf_results rows (dicts); a "sequence" key adds the sequence to each line and an
        optional "nis_mean" key fills the NIS column.
    notes : lines printed under the table (skipped strategies, data sources).

    Rows are ordered ICP only, fixed, predicted (the paper's three), then oracle, Hessian,
    Censi; the paper's numbers sit beside the first three. NEES is the 6-D pose NEES averaged
    over the frames with its 95% chi-square bounds (a single run's NEES is autocorrelated, so
    the bounds are too narrow); NIS is the average innovation NIS, the sounder single-run
    test (6 expected).
    """
    lines = [
        "| sequence | strategy | ADE (m) | FDE (m) | NEES mean [bounds] | NEES in | NIS mean "
        "| paper ADE / FDE |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def order(r: Mapping[str, Any]) -> tuple:
        return (str(r.get("sequence", "")), int(r.get("seed") or 0), _rank(r["strategy"]))

    for r in sorted(rows, key=order):
        finite = math.isfinite(r["nees_mean"])
        nees = (
            f"{r['nees_mean']:.2f} [{r['nees_lower']:.2f}, {r['nees_upper']:.2f}]"
            if finite
            else "-"
        )
        ref = PAPER.get(r["strategy"])
        lines.append(
            f"| {r.get('sequence', '')}{seed_tag(r)} | {label(r['strategy'])} | {_num(r['ade_m'])} "
            f"| {_num(r['fde_m'])} | {nees} | {_num(r['nees_frac_inside'], '.2f')} "
            f"| {_num(r.get('nis_mean'), '.2f')} "
            f"| {f'{ref[0]:.5f} / {ref[1]:.5f}' if ref else ''} |"
        )
    return "\n".join(lines + ([""] if notes else []) + list(notes))


def results_table(evaluations: Sequence[SequenceEvaluation], config_hash: str = "") -> str:
    """:func:`table_markdown` of evaluations, with NIS, skipped strategies and data sources."""
    rows, notes = [], []
    for ev in evaluations:
        rows += [
            {**row, "sequence": ev.sequence}
            for row in kf_rows(ev, config_hash)
            if row["skipped_reason"] is None
        ]
    if len(evaluations) > 1:
        notes = [
            "",
            f"Over {len(evaluations)} runs (sequences x seeds), mean and 95% t-interval:",
            "",
            summary_markdown(run_summary(rows)),
            "",
        ] + notes
    for ev in evaluations:
        notes += [
            f"- {ev.sequence} {label(r.strategy)}: skipped, {r.skipped}"
            for r in ev.results
            if r.skipped is not None
        ]
        notes.append(
            f"- {ev.sequence}: frames {ev.frames[0]}..{ev.frames[-1]} ({len(ev.frames)}, "
            f"{int(ev.measured.sum())} measured), IMU {ev.imu_source}, extrinsic "
            f"{ev.extrinsic_source}, level frame {ev.level_source}, measurements "
            f"{ev.measurement_mode}"
        )
    return table_markdown(rows, notes)


def write_kf_results(
    root: str | Path,
    evaluation: SequenceEvaluation,
    config_hash: str,
    model_uri: str | None = None,
    metadata: Mapping[str, Any] | None = None,
    summary: Mapping[str, Mapping[str, Any]] | None = None,
    regime: str | None = None,
) -> str:
    """Upsert one run's kf_results rows (a sequence and seed): key (sequence, strategy, config
    hash, seed), so a re-run with the same hash replaces its rows and never duplicates them."""
    import json

    from neucov import tables

    rows = kf_rows(evaluation, config_hash, model_uri, summary, regime)
    meta = {"config_hash": config_hash}
    meta.update({k: json.dumps(v, default=str) for k, v in dict(metadata or {}).items()})
    tables.write(root, "kf_results", tables.to_table("kf_results", rows, evaluation.sequence), meta)
    return str(root)
