"""The numbers of the report's Table 2 and Table 3, from table rows, and their markdown.

Table 2 scores every model of the predictions table and the baselines on the test scans with
neucov.learning.scoring.row_for (the KL and MAE of neucov.learning.loss: the same functions,
floor and direction conventions as `neucov evaluate-model`). Its headline is KL(Y||Y_hat) =
KL(N(0, Y) || N(0, Y_hat)), the Gaussian log-loss of the Monte Carlo target under the
prediction up to a constant per scan, beside the paper's direction KL(Y_hat||Y).

Table 3 summarises kf_results over the test drives (one drive: one sequence and seed): per
strategy the mean ADE and FDE with 95% Student-t intervals, the mean NEES and the share of drives
whose mean NEES lies inside its chi-square bounds; per strategy against ``fixed`` the paired
difference with its interval and the drives where the strategy is ahead; and the share of the
fixed -> honest-oracle gap it closes, (ADE_fixed - ADE_s) / (ADE_fixed - ADE_oracle_other_draws)
over the drives all three ran on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from neucov.evaluation import headroom
from neucov.evaluation.report import _rank, label, mean_interval
from neucov.evaluation.strategies import canonical

#: The strategy every paired difference is taken against, and the honest ceiling of the gap.
REFERENCE = headroom.BASELINE
CEILING = headroom.CEILING


# -- Table 3 ----------------------------------------------------------------------------------


def drive_key(row: Mapping[str, Any]) -> tuple[str, int]:
    return (str(row.get("sequence", "")), int(row.get("seed") or 0))


def ran_rows(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[tuple[str, int], Mapping]]:
    """strategy (canonical name) -> drive -> its kf_results row, for the rows that ran (not
    skipped, finite ADE). An ``oracle`` row yields to an ``oracle_own_map`` row of its drive."""
    out: dict[str, dict[tuple[str, int], Mapping]] = {}
    ordered = sorted(rows, key=lambda r: r["strategy"] != canonical(r["strategy"]))
    for r in ordered:
        if r.get("skipped_reason") is not None or not math.isfinite(float(r["ade_m"])):
            continue
        out.setdefault(canonical(r["strategy"]), {}).setdefault(drive_key(r), r)
    return {s: out[s] for s in sorted(out, key=_rank)}


def _interval(values: Sequence[float]) -> dict[str, float]:
    mean, lo, hi = mean_interval(values)
    return {"mean": mean, "ci95_low": lo, "ci95_high": hi}


def _paired(mine: Mapping, ref: Mapping, key: str) -> dict[str, Any]:
    common = sorted(set(mine) & set(ref))
    d = [float(mine[k][key]) - float(ref[k][key]) for k in common]
    return {**_interval(d), "n_drives": len(d), "n_ahead": int(sum(v < 0 for v in d))}


def table3(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Table 3 of kf_results rows (one evaluation: the rows of one config hash).

    Returns {"drives": [[sequence, seed], ...], "strategies": {name: entry}} with, per strategy,
    n_drives, ade_m and fde_m ({mean, ci95_low, ci95_high}), nees_mean (mean over the drives
    with a NEES), nees_drives_inside [k, n], and (other than ``fixed``, when ``fixed`` ran)
    ade_minus_fixed_m / fde_minus_fixed_m ({mean, ci95_low, ci95_high, n_drives, n_ahead}) and
    gap_share (NaN without an ``oracle_other_draws`` row or a gap).
    """
    by = ran_rows(rows)
    out: dict[str, Any] = {}
    for s, drives in by.items():
        runs = list(drives.values())
        nees = [r for r in runs if math.isfinite(float(r["nees_mean"]))]
        inside = [r["nees_lower"] <= r["nees_mean"] <= r["nees_upper"] for r in nees]
        entry: dict[str, Any] = {
            "label": label(s),
            "n_drives": len(runs),
            "ade_m": _interval([float(r["ade_m"]) for r in runs]),
            "fde_m": _interval([float(r["fde_m"]) for r in runs]),
            "nees_mean": float(np.mean([r["nees_mean"] for r in nees])) if nees else math.nan,
            "nees_drives_inside": [int(sum(inside)), len(inside)],
        }
        if REFERENCE in by and s != REFERENCE:
            entry["ade_minus_fixed_m"] = _paired(drives, by[REFERENCE], "ade_m")
            entry["fde_minus_fixed_m"] = _paired(drives, by[REFERENCE], "fde_m")
            entry["gap_share"] = gap_share(by, s)
        out[s] = entry
    drives = sorted({k for d in by.values() for k in d})
    return {"drives": [list(k) for k in drives], "strategies": out}


def gap_share(by: Mapping[str, Mapping], strategy: str) -> float:
    """(ADE_fixed - ADE_s) / (ADE_fixed - ADE_oracle_other_draws), mean ADEs over the drives
    where all three ran (neucov.evaluation.headroom); NaN when a row is missing or there is no
    gap."""
    if REFERENCE not in by or CEILING not in by or strategy not in by:
        return math.nan
    common = set(by[REFERENCE]) & set(by[CEILING]) & set(by[strategy])
    if not common:
        return math.nan

    def ade(s: str) -> float:
        return float(np.mean([by[s][k]["ade_m"] for k in common]))

    return headroom.gap_share(ade(strategy), ade(REFERENCE), ade(CEILING))


def _ci(v: Mapping[str, float], scale: float = 1.0, fmt: str = ".3f") -> str:
    mean, lo, hi = (scale * v[k] for k in ("mean", "ci95_low", "ci95_high"))
    if not math.isfinite(mean):
        return "-"
    if not math.isfinite(lo):
        return format(mean, fmt)
    return f"{mean:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"


def table3_markdown(t3: Mapping[str, Any], compact: bool = False) -> str:
    """Table 3 in centimetres: ADE, FDE, NEES, then the paired comparison with ``fixed``;
    ``compact`` (the README's summary) leaves out FDE and the floor-sensitivity rows."""
    from neucov.evaluation.strategies import FLOOR_ROW_PREFIX

    fde = "" if compact else " FDE (cm) [95% CI] |"
    lines = [
        f"| strategy | drives | ADE (cm) [95% CI] |{fde} NEES mean | drives with NEES inside "
        "bounds | ADE - fixed (cm) [95% CI] | drives ahead of fixed | share of the fixed -> "
        "honest-oracle gap |",
        "|---|---|---|" + ("" if compact else "---|") + "---|---|---|---|---|",
    ]
    for name, e in t3["strategies"].items():
        if compact and name.startswith(FLOOR_ROW_PREFIX):
            continue
        k, n = e["nees_drives_inside"]
        paired = e.get("ade_minus_fixed_m")
        gap = e.get("gap_share", math.nan)
        ahead = f"{paired['n_ahead']}/{paired['n_drives']}" if paired else "-"
        lines.append(
            f"| {e['label']} | {e['n_drives']} | {_ci(e['ade_m'], 100)} "
            + ("" if compact else f"| {_ci(e['fde_m'], 100)} ")
            + f"| {'-' if not math.isfinite(e['nees_mean']) else format(e['nees_mean'], '.2f')} "
            f"| {f'{k}/{n}' if n else '-'} "
            f"| {_ci(paired, 100) if paired else '-'} "
            f"| {ahead} "
            f"| {format(gap, '.1%') if math.isfinite(gap) else '-'} |"
        )
    return "\n".join(lines)


# -- Table 2 ----------------------------------------------------------------------------------


def table2_rows(
    Y_gt: np.ndarray,
    predictions: Mapping[str, np.ndarray],
    baselines: Mapping[str, tuple[str, np.ndarray, np.ndarray | None]],
    segments: Sequence[str | None] | None = None,
) -> list[dict[str, Any]]:
    """Table 2's rows: each model, then each baseline, scored against the (B, 6, 6) targets.

    predictions : label -> (B, 6, 6) predicted covariances, NaN for a scan the model has no
        prediction of (left out of its metrics and counted invalid).
    baselines : label -> (kind, (B, 6, 6) covariances, (B, 6, 6) targets or None), kind
        "baseline" or "reference"; the targets replace Y_gt for that row (the noise
        reference scores one half of the trials against the other).
    segments : each scan's segment of the drive (None: unlabelled), for the per-segment
        median and mean of KL(Y||Y_hat).
    """
    from neucov.learning import row_for, untrained_label

    starting_point = untrained_label("")  # a model's starting point, stored beside the model
    methods = [
        (name, "untrained" if starting_point in name else "model", Y, None)
        for name, Y in predictions.items()
    ]
    methods += [(name, kind, Y, target) for name, (kind, Y, target) in baselines.items()]
    seg = np.asarray([s or "" for s in (segments or [None] * len(Y_gt))])
    names = sorted({s for s in seg if s})
    out = []
    for name, kind, Y_hat, target in methods:
        Y = Y_gt if target is None else target
        r = row_for(name, kind, np.asarray(Y_hat, dtype=np.float64), np.asarray(Y))
        per_segment = {}
        for n in names:
            v = r.kl_target_per_scan[(seg == n) & np.isfinite(r.kl_target_per_scan)]
            per_segment[n] = {
                "n_scans": int((seg == n).sum()),
                "kl_target_median": float(np.median(v)) if len(v) else math.nan,
                "kl_target_mean": float(np.mean(v)) if len(v) else math.nan,
            }
        out.append(
            {
                "method": name,
                "kind": kind,
                "n_scans": r.n_scans,
                "n_invalid": r.n_invalid,
                "kl_target_median": r.kl_target_median,
                "kl_target_mean": r.kl_target_mean,
                "kl_median": r.kl_median,
                "kl_mean": r.kl,
                "mae": r.mae,
                "per_segment": per_segment,
                # In the order of the report's test_scans; NaN where the method has none.
                "kl_target_per_scan": [float(v) for v in r.kl_target_per_scan],
            }
        )
    return out


def _g(v: float) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.4g}"


def table2_markdown(rows: Sequence[Mapping[str, Any]], compact: bool = False) -> str:
    """Table 2, then (when the scans carry segment labels) the median KL(Y||Y_hat) per segment;
    ``compact`` (the README's summary): both KL directions' centres, no segments."""
    if compact:
        lines = [
            "| method | kind | KL(Y‖Ŷ) median | KL(Y‖Ŷ) mean | KL(Ŷ‖Y) median |",
            "|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['method']} | {r['kind']} | {_g(r['kl_target_median'])} "
                f"| {_g(r['kl_target_mean'])} | {_g(r['kl_median'])} |"
            )
        return "\n".join(lines)
    lines = [
        "| method | kind | scans (invalid) | KL(Y‖Ŷ) median | KL(Y‖Ŷ) mean | KL(Ŷ‖Y) median "
        "| KL(Ŷ‖Y) mean | MAE |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['kind']} | {r['n_scans']} ({r['n_invalid']}) "
            f"| {_g(r['kl_target_median'])} | {_g(r['kl_target_mean'])} | {_g(r['kl_median'])} "
            f"| {_g(r['kl_mean'])} | {_g(r['mae'])} |"
        )
    segments = list(rows[0]["per_segment"]) if rows else []
    if segments:
        counts = {s: rows[0]["per_segment"][s]["n_scans"] for s in segments}
        lines += [
            "",
            "Median KL(Y‖Ŷ) per segment of the drive (test scans in the segment):",
            "",
            "| method | " + " | ".join(f"{s} ({counts[s]})" for s in segments) + " |",
            "|---|" + "---|" * len(segments),
        ]
        for r in rows:
            cells = " | ".join(_g(r["per_segment"][s]["kl_target_median"]) for s in segments)
            lines.append(f"| {r['method']} | {cells} |")
    return "\n".join(lines)
