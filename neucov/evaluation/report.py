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
from neucov.evaluation.run import SequenceEvaluation

LABELS = {
    "icp_only": "ICP only",
    "fixed": "Fixed covariance (sequence mean)",
    "predicted": "Predicted covariance",
    "oracle": "Oracle (Monte Carlo) covariance",
    "hessian": "Hessian (closed form)",
    "censi": "Censi (closed form)",
}
#: The paper's Table 3 (ADE, FDE in metres) on its one sequence.
PAPER = {
    "icp_only": (0.05609, 0.05321),
    "fixed": (0.02998, 0.04127),
    "predicted": (0.02097, 0.02072),
}


def evaluation_hash(parts: Mapping[str, Any]) -> str:
    """16 hex digits over everything that changes the evaluation's numbers (settings, frames,
    covariance config hash, model URI)."""
    return stable_hash(dict(parts))


def kf_rows(
    evaluation: SequenceEvaluation, config_hash: str, model_uri: str | None = None
) -> list[dict[str, Any]]:
    """kf_results rows (without the sequence, which is the partition), one per strategy.

    The NEES and NIS columns are NaN for ICP only, which claims no covariance, and every metric is
    NaN for a skipped strategy, whose row says why in `skipped_reason`.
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
            }
        )
    return rows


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
    rank = list(LABELS)
    for r in sorted(rows, key=lambda r: (str(r.get("sequence", "")), rank.index(r["strategy"]))):
        finite = math.isfinite(r["nees_mean"])
        nees = (
            f"{r['nees_mean']:.2f} [{r['nees_lower']:.2f}, {r['nees_upper']:.2f}]"
            if finite
            else "-"
        )
        ref = PAPER.get(r["strategy"])
        lines.append(
            f"| {r.get('sequence', '')} | {LABELS[r['strategy']]} | {_num(r['ade_m'])} "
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
        notes += [
            f"- {ev.sequence} {LABELS[r.strategy]}: skipped, {r.skipped}"
            for r in ev.results
            if r.skipped is not None
        ]
        notes.append(
            f"- {ev.sequence}: frames {ev.frames[0]}..{ev.frames[-1]} ({len(ev.frames)}, "
            f"{int(ev.measured.sum())} measured), IMU {ev.imu_source}, extrinsic "
            f"{ev.extrinsic_source}, measurements {ev.measurement_mode}"
        )
    return table_markdown(rows, notes)


def write_kf_results(
    root: str | Path,
    evaluation: SequenceEvaluation,
    config_hash: str,
    model_uri: str | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> str:
    """Upsert one sequence's kf_results rows: key (sequence, strategy, config hash), so a re-run
    with the same hash replaces its rows and a (sequence, config hash) never has duplicates."""
    import json

    from neucov import tables

    rows = kf_rows(evaluation, config_hash, model_uri)
    meta = {"config_hash": config_hash}
    meta.update({k: json.dumps(v, default=str) for k, v in dict(metadata or {}).items()})
    tables.write(root, "kf_results", tables.to_table("kf_results", rows, evaluation.sequence), meta)
    return str(root)
