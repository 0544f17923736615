"""Trained study (or demo) models on more held-out sequences: Table 2 and Table 3 over every test
sequence, with intervals over training seeds and over sequences. The README's "More test
sequences" numbers, and the demo's "eight more held-out drives", come from this script.

The study (`neucov demo --profile study`) holds out four test sequences (09-12); intervals over
four sequences are wide. More simulated sequences (never used for training, validation or any
setting) give more. On a copy of the study's data root, with the models already trained there:

    EXTRA='split.test_sequences=["09","10","11","12","13","14","15","16","17","18","19","20"]'
    for s in 13 14 15 16 17 18 19 20; do neucov simulate --profile study --sequence $s; done
    neucov generate --profile study --set "$EXTRA" -s 13 ... -s 20
    neucov evaluate-kalman --profile study --set "$EXTRA" --model-uri MODEL -s 13 ... -s 20 \\
        --strategies fixed,predicted,hessian_icp            # once per model
    .venv/bin/python scripts/study_more_test_sequences.py DATA_ROOT --extra 13 ... 20 \\
        --model blend-s0=models:/m-... [--model ...] [--set KEY=VALUE ...] --out results.json

The demo the same way (``--profile demo`` everywhere, its own test sequences in EXTRA, its
hybrid's URI from the `model_uri` of its Table 3 rows in kf_results).

Test drives are pre-registered now: `neucov generate` refuses a run whose split.test_sequences
differ from those of the profile's rows already in the tables, so the recipe above applies only
to tables made before that check (docs/results/*_2026-12-17.json); a profile's test drives are
otherwise fixed in data_catalog.yaml before any run.

(``--set`` as the CLI's, for a study generated with overrides such as local_map.map_draws=5:
every command above then takes the same ``--set``.) Table 2 reports the median KL over scans,
the acceptance's statistic, and the mean, the expected score that a proper score ranks by.

The extra sequences' rows have their own config hash (the split plan is in it); their test rows
are capped with the others' by split.n_test, so some of their frames have no Monte Carlo row
(the fixed covariance is then the mean over the rows that exist, and the oracle is skipped).
Table 2's mean and calibrated closed-form baselines come from the study's own training rows
(`evaluate_model(train_config_hash=...)`), never from test rows. Table 3 reads the kf_results
table: for each model, sequence and strategy the latest row.
Models are labelled BASE-sSEED; intervals over seeds group the labels by BASE.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from neucov.config import deep_update, parse_overrides
from neucov.evaluation.report import mean_interval as interval
from neucov.flows import tracking
from neucov.flows.catalog import Catalog
from neucov.learning.scoring import evaluate_model
from neucov.learning.table2 import frame_segments
from neucov.sql import connect

STRATEGIES = {"icp_only": "ICP only", "fixed": "fixed", "predicted": "predicted",
              "hessian_icp": "Hessian at the ICP result"}  # fmt: skip
BASELINES = ("mean covariance (train)", "Hessian at the ICP result x")


def fmt(values, digits: int = 3) -> str:
    m, lo, hi = interval(values)
    return f"{m:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def base_of(label: str) -> str:
    return label.rsplit("-s", 1)[0]


def table2_per_scan(catalog, cfg, train_hash, models, dataset):
    """{method: (N,) floored KL(Y||Y_hat)}, and the (sequence, segment) of each test scan."""
    table = evaluate_model(
        catalog.store(),
        lambda s: catalog.open_sequence(dataset, s),
        cfg,
        models,
        write=False,
        train_config_hash=train_hash,
    )
    segments = {s: frame_segments(catalog.path(dataset), s) for s, _ in table.keys}
    keys = [(s, segments[s].get(f, "")) for s, f in table.keys]
    return {r.method: r.kl_target_per_scan for r in table.rows}, keys


def kalman_ade(catalog, sequences: list[str], uris: dict[str, str]):
    """{label: {strategy: {sequence: ADE cm}}} from the kf_results table, the latest row of each
    (model, sequence, strategy). Only "predicted" rows name a model: the other strategies do not
    depend on it, so every label shares their latest rows."""
    con = connect({"kf_results": catalog.table_uri("kf_results")})
    rows = con.sql(
        "SELECT model_uri, sequence, strategy, ade_m FROM kf_results WHERE seed = 0 "
        "QUALIFY row_number() OVER (PARTITION BY model_uri, sequence, strategy "
        "ORDER BY created_at DESC) = 1"
    ).fetchall()
    shared: dict[str, dict[str, float]] = defaultdict(dict)
    own: dict[str, dict[str, float]] = defaultdict(dict)
    by_uri = {uri: label for label, uri in uris.items()}
    for uri, sequence, strategy, ade_m in rows:
        if strategy not in STRATEGIES or sequence not in sequences:
            continue
        if strategy == "predicted" and uri in by_uri:
            own[by_uri[uri]][sequence] = 100.0 * ade_m
        elif strategy != "predicted" and uri is None:
            shared[strategy][sequence] = 100.0 * ade_m
    return {label: {**shared, "predicted": own[label]} for label in uris}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data_root", type=Path)
    ap.add_argument("--profile", default="study")
    ap.add_argument("--dataset", default="sim")
    ap.add_argument("--extra", nargs="+", required=True, help="the added test sequences")
    ap.add_argument("--model", action="append", required=True, help="LABEL=MODEL_URI")
    ap.add_argument(
        "--table2-bases",
        nargs="*",
        help="the bases whose models enter Table 2 (default: all; none: the baselines only)",
    )
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE, as the CLI's --set")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    catalog = Catalog.load(None, args.data_root)
    overrides = parse_overrides(args.set)
    cfg = catalog.config(args.profile, overrides)
    study_test = [str(s) for s in cfg.split.test_sequences]
    extra_cfg = catalog.config(
        args.profile,
        deep_update(overrides, {"split": {"test_sequences": study_test + list(args.extra)}}),
    )
    uris = dict(item.split("=", 1) for item in args.model)
    tracking.use_catalog(catalog)
    bases = sorted({base_of(label) for label in uris})
    table2_bases = bases if args.table2_bases is None else args.table2_bases
    models = {
        label: tracking.load_scan_model(uri)
        for label, uri in uris.items()
        if base_of(label) in table2_bases
    }

    # Table 2: the study's test rows and the extra sequences' test rows, study baselines for both.
    per_scan: dict[str, list] = defaultdict(list)
    keys: list = []
    for c in (cfg, extra_cfg):
        scans, k = table2_per_scan(catalog, c, cfg.result_hash(), models, args.dataset)
        if c is extra_cfg:  # its split also names the study's sequences: keep only the new ones
            keep = np.array([s in args.extra for s, _ in k])
            scans = {m: v[keep] for m, v in scans.items() if v is not None}
            k = [x for x, kept in zip(k, keep, strict=True) if kept]
        for m, v in scans.items():
            if v is not None:
                per_scan[m].append(v)
        keys += k
    kl = {m: np.concatenate(v) for m, v in per_scan.items() if len(v) == 2}
    sequences = np.array([s for s, _ in keys])
    segments = np.array([g for _, g in keys])
    base_rows = [m for m in kl if m.startswith(BASELINES)]
    report: dict = {"n_scans": len(keys), "sequences": sorted(set(sequences))}
    lines = [f"Table 2, KL(Y||Y_hat) (floored) on {len(keys)} test scans "
             f"of {len(set(sequences))} sequences", ""]  # fmt: skip
    groups = {"all": np.ones(len(keys), bool),
              f"profile's test ({', '.join(study_test)})": np.isin(sequences, study_test),
              "extra": np.isin(sequences, args.extra)}  # fmt: skip
    groups.update({f"segment {g}": segments == g for g in sorted(set(segments)) if g})
    # The median is the acceptance's statistic; the mean is the expected score, which a proper
    # score ranks by.
    for stat, reduce in (("median", np.nanmedian), ("mean", np.nanmean)):
        table = report["table2" if stat == "median" else "table2_mean"] = {}
        lines += [f"{stat} per group:"]
        for name, mask in groups.items():
            cells = {}
            for base in table2_bases:
                labels = [x for x in models if base_of(x) == base]
                cells[base] = fmt([reduce(kl[x][mask]) for x in labels])
            for m in base_rows:
                cells[m] = f"{reduce(kl[m][mask]):.3f}"
            table[name] = {"n": int(mask.sum()), **cells}
            lines.append(f"- {name} ({int(mask.sum())} scans): " + "; ".join(
                f"{k} {v}" for k, v in cells.items()))  # fmt: skip
        # Over sequences: each sequence's statistic, the seeds averaged, against each baseline.
        lines += [
            "",
            f"{stat} KL per sequence, model - baseline (seeds averaged), t over sequences:",
        ]
        over = report["table2_over_sequences" + ("" if stat == "median" else "_mean")] = {}
        for base in table2_bases:
            labels = [x for x in models if base_of(x) == base]
            for m in base_rows:
                diffs = []
                for s in sorted(set(sequences)):
                    mask = sequences == s
                    model = np.mean([reduce(kl[x][mask]) for x in labels])
                    diffs.append(model - reduce(kl[m][mask]))
                ahead = int(np.sum(np.array(diffs) < 0))
                over[f"{base} - {m}"] = {
                    "interval": interval(diffs),
                    "ahead": ahead,
                    "n": len(diffs),
                }
                lines.append(f"- {base} - {m}: {fmt(diffs)}, ahead on {ahead}/{len(diffs)}")
        lines.append("")

    # Table 3 from kf_results.
    ade = kalman_ade(catalog, study_test + list(args.extra), uris)
    report["table3_ade_cm"] = {k: {s: dict(v) for s, v in d.items()} for k, d in ade.items()}
    lines += ["", "Table 3, ADE (cm):"]
    for base in bases:
        labels = [x for x in uris if base_of(x) == base]
        seqs = sorted(set.intersection(*[set(ade[x]["predicted"]) for x in labels]))
        lines.append(f"- {base}, {len(labels)} seeds, {len(seqs)} sequences {seqs}:")
        for strategy, label in STRATEGIES.items():
            means = [np.mean([ade[x][strategy][s] for s in seqs]) for x in labels]
            lines.append(f"  - {label}: {np.mean(means):.3f} (over seeds {fmt(means)})")
        for a, b in (("predicted", "fixed"), ("predicted", "hessian_icp"), ("fixed", "icp_only")):
            per_seq = [np.mean([ade[x][a][s] - ade[x][b][s] for x in labels]) for s in seqs]
            seed_means = [np.mean([ade[x][a][s] - ade[x][b][s] for s in seqs]) for x in labels]
            ahead = int(np.sum(np.array(per_seq) < 0))
            lines.append(f"  - {a} - {b}: over seeds {fmt(seed_means)}; over sequences "
                         f"{fmt(per_seq)}, ahead on {ahead}/{len(seqs)}")  # fmt: skip
            report.setdefault("table3_differences", {})[f"{base}: {a} - {b}"] = {
                "over_seeds": interval(seed_means), "over_sequences": interval(per_seq),
                "ahead": ahead, "n_sequences": len(seqs)}  # fmt: skip
    print("\n".join(lines))
    if args.out:
        args.out.write_text(json.dumps(report, indent=1, default=float) + "\n")


if __name__ == "__main__":
    main()
