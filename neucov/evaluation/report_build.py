"""`write_report`: the results report (report.md, report.json, figures) generated from the tables.

Every number is read from the tables (covariances, predictions, kf_results, configs, trials), each
at the version it had when the report started (the versions are in the header), and computed by
neucov.evaluation.report_tables; the figures come from neucov.evaluation.report_figures. Nothing
is typed in: running the report again on the same table versions gives the same numbers.

The header says what produced the numbers: profile, the covariances' config hash, the Kalman
evaluation's config hash and the models, the code's git commit (the package version outside a
checkout), the date (UTC), the machine (processor, cores, memory) and the table versions.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from neucov import tables as tbl
from neucov.evaluation import report_figures, report_tables
from neucov.evaluation.report_header import (
    TABLES,
    choose_kf_hash,
    code_version,
    commit_label,
    config_summary,
    header_markdown,
    machine,
    table_versions,
)
from neucov.store import CovarianceStore


@dataclass(frozen=True)
class ReportSources:
    """Where a report's numbers come from.

    config_hash, engine : the covariance rows (Table 2's targets and baselines, the figures).
    tables : table name -> root (a local folder or URL), at least those of :data:`TABLES`.
    kf_config_hash : the Kalman evaluation to report (default: the newest one made on
        config_hash's covariances, else the newest one).
    kl_direction : the direction the calibrated closed-form baselines are fitted in
        (the train section's kl_direction).
    map_draws : the prior-map draws of the trials (the noise reference's halves).
    reader_for : sequence -> dataset reader (poses and scans of the map figure).
    segments_for : sequence -> {frame: segment} (the per-segment breakdown; {} for none).
    frames_root : the Kalman plots' folder (reports/kalman), holding per evaluation hash the
        per-frame errors written with its plots (neucov.evaluation.trajectory_plots).
    model_info : model URI -> what the tracking store knows of it (its run id and metrics:
        the header's mlflow_runs); {} for nothing.
    """

    profile: str
    config_hash: str
    engine: str
    tables: Mapping[str, str]
    kf_config_hash: str | None = None
    kl_direction: str = "target_to_prediction"
    map_draws: int = 1
    reader_for: Callable[[str], Any] | None = None
    segments_for: Callable[[str], Mapping[int, str]] | None = None
    frames_root: Path | None = None
    model_info: Callable[[str], Mapping[str, Any]] | None = None


@dataclass(frozen=True)
class Report:
    markdown: str
    data: dict[str, Any]
    files: list[Path]


# -- Table 2 inputs ---------------------------------------------------------------------------


def _model_label(name: str | None, uri: str, names: Sequence[str | None]) -> str:
    """The model's name in the predictions table, with its URI when the name is not unique."""
    if name and list(names).count(name) == 1:
        return name
    return f"{name or 'model'} ({uri})"


def table2_inputs(store: CovarianceStore, con, sources: ReportSources):
    """(keys, Y_gt, predictions, baselines, segments, models) of the test scans; see
    report_tables.table2_rows. No test rows: no keys, an empty (0, 6, 6) Y_gt and nothing to
    score (the report says so)."""
    from neucov.learning import CLOSED_FORM_ROWS, fit_closed_form_scale, trial_halves

    h, engine = sources.config_hash, sources.engine
    test = [r for r in store.rows(h, engine, split="test") if np.isfinite(r.Y).all()]
    train = [r for r in store.rows(h, engine, split="train") if np.isfinite(r.Y).all()]
    if not test:
        return [], np.zeros((0, 6, 6)), {}, {}, None, []
    keys = [(r.sequence, r.frame) for r in test]
    index = {k: i for i, k in enumerate(keys)}
    Y_gt = np.stack([r.Y for r in test])
    by_model: dict[str, tuple[str | None, np.ndarray]] = {}
    for seq, frame, cov, uri, name in con.execute(
        "SELECT sequence, frame, cov, model_uri, model_name FROM predictions ORDER BY model_uri"
    ).fetchall():
        i = index.get((str(seq), int(frame)))
        if i is None:
            continue
        Y = by_model.setdefault(uri, (name, np.full_like(Y_gt, np.nan)))[1]
        Y[i] = np.asarray(cov, dtype=np.float64).reshape(6, 6)
    names = [n for n, _ in by_model.values()]
    predictions = {_model_label(n, uri, names): Y for uri, (n, Y) in by_model.items()}
    models = [{"model_uri": uri, "model_name": n} for uri, (n, _) in by_model.items()]
    baselines: dict[str, tuple[str, np.ndarray, np.ndarray | None]] = {}
    if train:
        mean = np.stack([r.Y for r in train]).mean(axis=0)
        baselines["mean covariance (train)"] = (
            "baseline",
            np.broadcast_to(mean, Y_gt.shape).copy(),
            None,
        )
    for text, kind, column in CLOSED_FORM_ROWS:
        C = np.stack([r.closed_form(column) for r in test])
        if np.isfinite(C).all(axis=(1, 2)).any():
            baselines[text] = (kind, C, None)
        C_train = np.stack([r.closed_form(column) for r in train]) if train else None
        if kind == "baseline" and C_train is not None and np.isfinite(C_train).all():
            import torch

            Y_train = torch.as_tensor(np.stack([r.Y for r in train]))
            s = fit_closed_form_scale(Y_train, torch.as_tensor(C_train), sources.kl_direction)
            fitted = "KL(Y‖Ŷ)" if sources.kl_direction == "target_to_prediction" else "KL(Ŷ‖Y)"
            baselines[f"{text} x {s:.3g} (scale fitted on train, {fitted})"] = (
                "baseline", s * C, None,
            )  # fmt: skip
    Y_even, Y_odd = trial_halves(
        store.uri("trials"), keys, h, engine, sources.map_draws
    ) if "trials" in store.tables else (None, None)  # fmt: skip
    if Y_even is not None and np.isfinite(Y_even).all(axis=(1, 2)).any():
        baselines["noise reference (MC half vs half)"] = ("reference", Y_even, Y_odd)
    segments = None
    if sources.segments_for is not None:
        by_seq = {s: sources.segments_for(s) for s in sorted({k[0] for k in keys})}
        segments = [by_seq[s].get(f) for s, f in keys]
    return keys, Y_gt, predictions, baselines, segments, models


# -- the report -------------------------------------------------------------------------------


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (dt.datetime, dt.date)):
        return value.isoformat()
    if isinstance(value, Path):
        return str(value)
    return str(value)


def _finite(value: Any) -> Any:
    """JSON has no NaN: non-finite floats become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


@contextlib.contextmanager
def _one_torch_thread():
    """Table 2 factorises thousands of 6x6 matrices one at a time: a thread pool only adds its
    synchronisation (measured on a loaded 2-core machine: 1.8 ms per Cholesky with 2 threads,
    1.4 us with 1)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def write_report(sources: ReportSources, out_dir: str | Path) -> Report:
    """Write report.md, report.json, summary.md (the README's results block) and the figures
    into ``out_dir``; returns what it wrote."""
    with _one_torch_thread():
        return _write_report(sources, out_dir)


def _write_report(sources: ReportSources, out_dir: str | Path) -> Report:
    from neucov.learning import UNTRAINED_SUFFIX
    from neucov.sql import connect

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    roots = {n: str(r) for n, r in sources.tables.items() if n in TABLES}
    versions = table_versions(roots)
    pinned = {n: v for n, v in versions.items() if v is not None}
    con = connect(roots, pinned)
    store = CovarianceStore(roots, versions.get("covariances"))
    try:
        kf_all = con.sql("SELECT * FROM kf_results").to_arrow_table().to_pylist()
        kf_hash, why = (
            (sources.kf_config_hash, "given")
            if sources.kf_config_hash
            else choose_kf_hash(kf_all, tbl.history(roots["kf_results"]) if kf_all else [],
                                sources.config_hash)
        )  # fmt: skip
        kf = [r for r in kf_all if r["config_hash"] == kf_hash]
        keys, Y_gt, predictions, baselines, segments, models = table2_inputs(store, con, sources)
        config = config_summary(con, sources.config_hash)
    finally:
        con.close()
    t2 = report_tables.table2_rows(Y_gt, predictions, baselines, segments)
    t3 = report_tables.table3(kf)
    header = {
        "profile": sources.profile,
        "covariance_config_hash": sources.config_hash,
        "engine": sources.engine,
        "kalman_config_hash": kf_hash,
        "kalman_config_chosen": why,
        "models": models,
        "code": code_version(),
        "date_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine(),
        "tables": {n: {"root": roots[n], "version": versions[n]} for n in versions},
        "config": config,
        "mlflow_runs": [
            dict(info)
            for info in (
                sources.model_info(m["model_uri"])
                if sources.model_info and not m["model_uri"].endswith(UNTRAINED_SUFFIX)
                else {}
                for m in models
            )
            if info
        ],
    }
    figures = report_figures.write_figures(
        out_dir, store, sources, keys, Y_gt, predictions, t3, kf_hash
    )
    if t2:
        figures["kl_by_method"] = report_figures.plot_kl_by_method(t2, out_dir / "kl_by_method.png")
    data = {
        "header": header,
        "table2": {"test_scans": [list(k) for k in keys], "rows": t2},
        "table3": t3,
        "figures": {k: (str(v.name) if isinstance(v, Path) else v) for k, v in figures.items()},
    }
    text = markdown(data)
    (out_dir / "report.md").write_text(text)
    (out_dir / "report.json").write_text(
        json.dumps(_finite(data), indent=1, default=_json_default) + "\n"
    )
    (out_dir / "summary.md").write_text(summary_markdown(data) + "\n")
    files = [out_dir / "report.md", out_dir / "report.json", out_dir / "summary.md"]
    files += [v for v in figures.values() if isinstance(v, Path)]
    return Report(text, data, files)


def markdown(data: Mapping[str, Any]) -> str:
    """report.md: header, Table 2, Table 3, figures."""
    t3, figures = data["table3"], data["figures"]
    drives = ", ".join(f"{s} seed {k}" for s, k in t3["drives"]) or "none"
    parts = [
        "# neucov results",
        "",
        header_markdown(data["header"]),
        "",
        "## Table 2: covariance prediction on the test scans",
        "",
        f"{len(data['table2']['test_scans'])} test scans. KL(Y‖Ŷ) = KL(N(0, Y) ‖ N(0, Ŷ)) with Y "
        "the Monte Carlo covariance, Ŷ the method's; KL(Ŷ‖Y) is the paper's direction. Both "
        "floored with diag((1 mm)², (0.1 mrad)²) on each side (neucov.learning.loss). The "
        "noise reference is KL between the two halves of each scan's trials.",
        "",
        report_tables.table2_markdown(data["table2"]["rows"])
        if data["table2"]["rows"]
        else f"No test rows for config hash {data['header']['covariance_config_hash']}.",
        "",
        "## Table 3: Kalman filter per measurement covariance",
        "",
        f"Drives: {drives}. Means over the drives with 95% Student-t intervals; NEES is the "
        "6-D pose NEES averaged over a drive's frames, inside its 95% chi-square bounds or not. "
        "Paired differences are per drive against the fixed covariance (negative: better), "
        "and the gap share is (ADE_fixed - ADE) / (ADE_fixed - ADE_oracle_other_draws).",
        "",
        report_tables.table3_markdown(t3) if t3["strategies"] else "No Kalman results.",
        "",
        "## Figures",
        "",
    ]
    for key, value in figures.items():
        if key.endswith("_note"):
            name = key[: -len("_note")]
            if name not in figures:
                parts += [f"- {name}: not drawn, {value}", ""]
            continue
        note = figures.get(f"{key}_note", "")
        parts += [f"![{key}]({value})", "", note, ""] if note else [f"![{key}]({value})", ""]
    return "\n".join(parts).rstrip() + "\n"


#: The README's results block lies between these two lines (`splice_summary`).
SUMMARY_BEGIN = (
    "<!-- results:begin (generated by `neucov report --readme README.md`; do not edit by hand) -->"
)
SUMMARY_END = "<!-- results:end -->"


def summary_markdown(data: Mapping[str, Any]) -> str:
    """The short results block (the README's): where it came from, Table 3 without FDE and the
    floor rows, Table 2's KL centres."""
    h, t3, t2 = data["header"], data["table3"], data["table2"]
    code, m = h["code"], h["machine"]
    drives = sorted({s for s, _ in t3["drives"]})
    seeds = sorted({k for _, k in t3["drives"]})
    commit = commit_label(code, short=True)
    return "\n".join(
        [
            f"Profile `{h['profile']}`, covariances config `{h['covariance_config_hash']}`, "
            f"commit `{commit}`, {h['date_utc']}, {m['cores']} cores, {m['memory_gib']} GiB "
            "memory.",
            f"{len(drives)} test drive(s) ({', '.join(drives) or 'none'}), filter seed(s) "
            f"{', '.join(map(str, seeds)) or 'none'}.",
            "",
            "Table 3, the Kalman filter with each measurement covariance (ADE in cm, mean over the "
            "drives with a 95% t-interval; paired differences against the deployable fixed "
            "covariance; FDE and the floor-sensitivity rows are in the report):",
            "",
            report_tables.table3_markdown(t3, compact=True)
            if t3["strategies"]
            else "No Kalman results.",
            "",
            f"Table 2, the covariance against the Monte Carlo target on the "
            f"{len(t2['test_scans'])} test scans (KL(Y‖Ŷ), the proper score when a target is a "
            "draw; KL(Ŷ‖Y) is the paper's direction):",
            "",
            report_tables.table2_markdown(t2["rows"], compact=True) if t2["rows"] else "No rows.",
        ]
    )


def splice_summary(path: str | Path, data: Mapping[str, Any]) -> None:
    """Replace what lies between SUMMARY_BEGIN and SUMMARY_END in the file with
    `summary_markdown` (written to a temporary name, then renamed).

    Raises DataError naming the file when it lacks either marker line."""
    from neucov.errors import DataError

    path = Path(path)
    text = path.read_text()
    lines = text.splitlines()
    try:
        begin, end = lines.index(SUMMARY_BEGIN), lines.index(SUMMARY_END)
    except ValueError:
        raise DataError(
            f"no results block: the file needs the lines {SUMMARY_BEGIN!r} and {SUMMARY_END!r}",
            path,
        ) from None
    if end < begin:
        raise DataError("the results block ends before it begins", path)
    out = [*lines[: begin + 1], summary_markdown(data), *lines[end:]]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(out) + ("\n" if text.endswith("\n") else ""))
    tmp.replace(path)


__all__ = [
    "Report",
    "ReportSources",
    "SUMMARY_BEGIN",
    "SUMMARY_END",
    "splice_summary",
    "summary_markdown",
    "write_report",
]
