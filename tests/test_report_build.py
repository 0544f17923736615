"""The results report (`neucov report`) against independent computations on hand-built tables.

Table 3 is recomputed with pandas and scipy.stats.t directly from the kf_results rows written;
Table 2's KL with torch.distributions; the header is checked against git itself; the strategy
styles are checked for repeats. The tables are written through neucov.tables, as the stages
write them, and the report reads them back through its own SQL.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from scipy import stats

from neucov import tables
from neucov.evaluation.report_build import ReportSources, write_report
from neucov.figures import STRATEGY_STYLES, strategy_styles
from neucov.learning.loss import RESOLUTION_VAR

HASH = "c0ffee0000000001"
KF_HASH = "kf00000000000001"
NOW = dt.datetime(2026, 12, 1, tzinfo=dt.UTC)
NAN = math.nan
ReportTables = ("covariances", "predictions", "kf_results", "configs", "trials")


def _spd(rng, scale_m=0.02, scale_rad=0.002) -> np.ndarray:
    A = rng.normal(size=(6, 6)) * np.r_[[scale_m] * 3, [scale_rad] * 3]
    return A @ A.T + np.diag([scale_m**2] * 3 + [scale_rad**2] * 3) * 0.1


def _cov_row(frame, split, Y, hessian=None, hessian_icp=None):
    nan36 = np.full(36, NAN)
    return {
        "frame": frame, "split": split, "n_trials": 8, "cov": Y, "mean": np.zeros(6),
        "cov_centered": Y, "cov_hessian": nan36 if hessian is None else hessian,
        "cov_censi": nan36, "cov_hessian_icp": nan36 if hessian_icp is None else hessian_icp,
        "cov_censi_icp": nan36,
        "regime": "paper", "cov_converged": Y, "n_converged": 8, "p_wrong_minimum": 0.0,
        "n_scan_points": 100, "n_map_points": 100, "n_map_scans": 6, "edge_policy": "partial",
        "partial_map": False, "frac_off": 0.0, "mean_fitness": 1.0, "mean_inlier_rmse": 0.01,
        "mean_iterations": 5.0, "engine": "open3d", "config_hash": HASH, "seconds": 0.1,
        "created_at": NOW,
    }  # fmt: skip


def _kf_row(strategy, ade, fde, nees=NAN, seed=0, skipped=None, config_hash=KF_HASH):
    return {
        "strategy": strategy, "ade_m": ade, "fde_m": fde, "nees_mean": nees, "nees_lower": 4.8,
        "nees_upper": 7.3, "nees_frac_inside": NAN, "nis_mean": NAN, "nis_lower": NAN,
        "nis_upper": NAN, "n_frames": 30, "n_measured": 30, "imu_source": "sim",
        "extrinsic_source": "sim", "measurement_mode": "shared", "skipped_reason": skipped,
        "model_uri": None, "config_hash": config_hash, "created_at": NOW, "seed": seed,
        "regime": "paper", "n_runs": 0, "ade_mean_runs_m": NAN, "ade_ci95_low_m": NAN,
        "ade_ci95_high_m": NAN,
    }  # fmt: skip


@pytest.fixture
def report_tables(tmp_path):
    """Covariances (train and test on sequences 00 and 01), predictions of one model (one test
    scan missing), kf_results of 5 drives, configs; returns (roots, truth)."""
    rng = np.random.default_rng(7)
    roots = {n: str(tmp_path / "tables" / n) for n in ReportTables}
    cov, pred, truth = {}, {}, {"test": [], "pred": [], "train": []}
    for seq in ("00", "01"):
        rows, prows = [], []
        for frame in range(10):
            Y = _spd(rng)
            split = "test" if frame % 2 else "train"
            rows.append(_cov_row(frame, split, Y, hessian=2.0 * Y, hessian_icp=3.0 * Y))
            if split == "test":
                truth["test"].append(((seq, frame), Y))
                if (seq, frame) != ("01", 9):  # one test scan without a prediction
                    P = Y * rng.lognormal(0, 0.3) + _spd(rng, 0.005, 0.0005)
                    prows.append({"frame": frame, "split": split, "cov": P,
                                  "model_uri": "runs:/abc/model", "model_name": "cylinder3d",
                                  "created_at": NOW})  # fmt: skip
                    truth["pred"].append(((seq, frame), P))
            else:
                truth["train"].append(Y)
        cov[seq], pred[seq] = rows, prows
        tables.write(roots["covariances"], "covariances", tables.to_table("covariances", rows, seq))
        tables.write(
            roots["predictions"], "predictions", tables.to_table("predictions", prows, seq)
        )
    kf = []
    for i, seq in enumerate(("00", "01", "02", "03", "04")):
        base = 0.015 + 0.002 * i
        drive = [
            _kf_row("icp_only", base * 1.2, base * 1.5, seed=i),
            _kf_row("fixed", base, base * 1.3, nees=5.0 + i, seed=i),
            _kf_row("predicted", base - 0.001 * (i % 3), base * 1.2, nees=6.0 + 0.5 * i, seed=i),
            _kf_row("oracle", base * 0.5, base * 0.6, nees=3.0 + i, seed=i),
            _kf_row("oracle_other_draws", base * 0.8, base, nees=4.0 + i, seed=i),
            _kf_row("mystery", base * 2, base * 2, nees=9.0, seed=i),
            _kf_row("hessian", NAN, NAN, seed=i, skipped="no closed form"),
            # Another evaluation's row: not in this report.
            _kf_row("fixed", 1.0, 1.0, seed=i, config_hash="other"),
        ]
        kf += [{**r, "sequence": seq} for r in drive]
        tables.write(roots["kf_results"], "kf_results", tables.to_table("kf_results", drive, seq),
                     {"config_hash": KF_HASH})  # fmt: skip
    cfg = {"perturbation": {"regime": "paper", "n_trials": 8}, "local_map": {"map_draws": 1}}
    tables.write(roots["configs"], "configs", tables.to_table("configs", [
        {"config_hash": HASH, "profile": "test", "config": json.dumps(cfg), "provenance": "{}",
         "created_at": NOW}]))  # fmt: skip
    truth["kf"] = pd.DataFrame(kf)
    return roots, truth


def _sources(roots, **kw) -> ReportSources:
    return ReportSources(
        profile="test", config_hash=HASH, engine="open3d", tables=roots,
        kf_config_hash=KF_HASH, **kw,
    )  # fmt: skip


def _t_interval(v: np.ndarray) -> tuple[float, float, float]:
    lo, hi = stats.t.interval(0.95, len(v) - 1, loc=v.mean(), scale=stats.sem(v))
    return float(v.mean()), float(lo), float(hi)


def test_table3_equals_a_recomputation_from_the_rows(report_tables, tmp_path):
    roots, truth = report_tables
    rep = write_report(_sources(roots), tmp_path / "out")
    got = json.loads((tmp_path / "out" / "report.json").read_text())["table3"]["strategies"]
    df = truth["kf"]
    df = df[(df.config_hash == KF_HASH) & df.skipped_reason.isna()]
    df = df.assign(strategy=df.strategy.replace({"oracle": "oracle_own_map"}))
    wide = df.pivot(index="sequence", columns="strategy", values="ade_m")
    assert set(got) == set(wide.columns)  # the skipped hessian is not a row
    # Unknown names sort last; the legacy `oracle` is reported as oracle_own_map.
    assert list(got)[-1] == "mystery" and "oracle_own_map" in got
    for s in wide.columns:
        rows = df[df.strategy == s]
        for col, key in (("ade_m", "ade_m"), ("fde_m", "fde_m")):
            mean, lo, hi = _t_interval(rows[col].to_numpy())
            assert got[s][key]["mean"] == pytest.approx(mean)
            assert got[s][key]["ci95_low"] == pytest.approx(lo)
            assert got[s][key]["ci95_high"] == pytest.approx(hi)
        nees = rows.nees_mean.dropna()
        if len(nees):
            assert got[s]["nees_mean"] == pytest.approx(nees.mean())
            inside = (rows.nees_lower <= rows.nees_mean) & (rows.nees_mean <= rows.nees_upper)
            assert got[s]["nees_drives_inside"] == [int(inside.sum()), len(nees)]
        if s == "fixed":
            assert "ade_minus_fixed_m" not in got[s]
            continue
        d = (wide[s] - wide["fixed"]).to_numpy()
        mean, lo, hi = _t_interval(d)
        paired = got[s]["ade_minus_fixed_m"]
        assert (paired["mean"], paired["ci95_low"], paired["ci95_high"]) == pytest.approx(
            (mean, lo, hi)
        )
        assert paired["n_ahead"] == int((d < 0).sum()) and paired["n_drives"] == 5
        gap = (wide["fixed"].mean() - wide[s].mean()) / (
            wide["fixed"].mean() - wide["oracle_other_draws"].mean()
        )
        assert got[s]["gap_share"] == pytest.approx(gap)
    assert got["oracle_other_draws"]["gap_share"] == pytest.approx(1.0)
    # The markdown shows the same numbers (cm).
    ade = got["predicted"]["ade_m"]
    assert f"{100 * ade['mean']:.3f} [{100 * ade['ci95_low']:.3f}, " in rep.markdown
    assert f"{got['predicted']['gap_share']:.1%}" in rep.markdown


def _kl(Y_p: np.ndarray, Y_q: np.ndarray) -> float:
    """KL(N(0, Y_p + F) || N(0, Y_q + F)), F the resolution floor both sides get."""
    F = torch.diag(torch.tensor(RESOLUTION_VAR, dtype=torch.float64))
    p = torch.distributions.MultivariateNormal(torch.zeros(6, dtype=torch.float64),
                                               torch.as_tensor(Y_p) + F)  # fmt: skip
    q = torch.distributions.MultivariateNormal(torch.zeros(6, dtype=torch.float64),
                                               torch.as_tensor(Y_q) + F)  # fmt: skip
    return float(torch.distributions.kl_divergence(p, q))


def test_table2_kl_equals_torch_distributions(report_tables, tmp_path):
    roots, truth = report_tables
    segments = {f: ("tunnel" if f < 5 else "field") for f in range(10)}
    write_report(_sources(roots, segments_for=lambda seq: segments), tmp_path / "out")
    t2 = json.loads((tmp_path / "out" / "report.json").read_text())["table2"]
    rows = {r["method"]: r for r in t2["rows"]}
    Y = dict(truth["test"])
    model = rows["cylinder3d"]
    kl = {k: _kl(Y[k], P) for k, P in truth["pred"]}  # KL(Y || Y_hat)
    assert model["n_scans"] == len(kl) == len(Y) - 1 and model["n_invalid"] == 1
    assert model["kl_target_median"] == pytest.approx(np.median(list(kl.values())), rel=1e-6)
    assert model["kl_target_mean"] == pytest.approx(np.mean(list(kl.values())), rel=1e-6)
    per_scan = dict(zip(map(tuple, t2["test_scans"]), model["kl_target_per_scan"], strict=True))
    assert per_scan[("01", 9)] is None  # no prediction: null, not a number
    for k, v in kl.items():
        assert per_scan[k] == pytest.approx(v, rel=1e-6)
    paper = [_kl(P, Y[k]) for k, P in truth["pred"]]  # KL(Y_hat || Y), the paper's
    assert model["kl_mean"] == pytest.approx(np.mean(paper), rel=1e-6)
    for name in ("tunnel", "field"):
        mine = [v for (seq, f), v in kl.items() if segments[f] == name]
        assert model["per_segment"][name]["kl_target_median"] == pytest.approx(np.median(mine))
    mean = np.mean(truth["train"], axis=0)
    base = [_kl(y, mean) for y in Y.values()]
    assert rows["mean covariance (train)"]["kl_target_median"] == pytest.approx(np.median(base))
    # The closed form the covariances table holds (here 2 Y, a KL that is known in closed form:
    # 0.5 * (6 / 2 - 6 + 6 ln 2) without the floor) is a baseline too.
    hess = rows["Hessian at ground truth"]
    assert hess["kl_target_mean"] == pytest.approx(
        np.mean([_kl(y, 2 * y) for y in Y.values()]), rel=1e-6
    )
    assert hess["kl_target_mean"] < 0.5 * (3 - 6 + 6 * math.log(2)) + 1e-9
    # A closed form of 3 Y calibrated on the training rows: the fitted scale undoes the 3 (up to
    # the floor, 0.25% of these variances) and the KL all but vanishes.
    (calibrated,) = [
        r for r in rows.values() if r["method"].startswith("Hessian at the ICP result x")
    ]
    scale = float(calibrated["method"].split(" x ")[1].split()[0])
    assert scale == pytest.approx(1 / 3, rel=0.02) and calibrated["kl_target_mean"] < 0.01


def test_header_carries_the_config_hashes_the_commit_and_the_versions(report_tables, tmp_path):
    roots, _ = report_tables
    rep = write_report(_sources(roots), tmp_path / "out")
    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True
    ).stdout.strip()
    assert len(commit) == 40
    head = rep.markdown.split("## Table 2")[0]
    assert HASH in head and KF_HASH in head and commit in head
    header = json.loads((tmp_path / "out" / "report.json").read_text())["header"]
    assert header["code"]["commit"] == commit and header["covariance_config_hash"] == HASH
    assert header["tables"]["kf_results"]["version"] == tables.version(roots["kf_results"])
    assert header["tables"]["trials"]["version"] is None  # no such table: said, not invented
    assert header["machine"]["cores"] >= 1 and header["config"]["regime"] == "paper"
    assert header["models"] == [{"model_uri": "runs:/abc/model", "model_name": "cylinder3d"}]


def test_the_kalman_evaluation_is_chosen_by_its_covariances(report_tables, tmp_path):
    """Without a hash the report takes the evaluation whose commits name these covariances."""
    roots, _ = report_tables
    meta = {"config_hash": "newer", "params": json.dumps({"covariance_config_hash": "else"})}
    row = {**_kf_row("fixed", 0.5, 0.5, config_hash="newer"),
           "created_at": NOW + dt.timedelta(days=1)}  # fmt: skip
    tables.write(roots["kf_results"], "kf_results", tables.to_table("kf_results", [row], "00"),
                 meta)  # fmt: skip
    tables.write(roots["kf_results"], "kf_results",
                 tables.to_table("kf_results", [_kf_row("icp_only", 0.02, 0.02)], "09"),
                 {"config_hash": KF_HASH,
                  "params": json.dumps({"covariance_config_hash": HASH})})  # fmt: skip
    sources = ReportSources(profile="test", config_hash=HASH, engine="open3d", tables=roots)
    rep = write_report(sources, tmp_path / "out")
    assert rep.data["header"]["kalman_config_hash"] == KF_HASH
    other = ReportSources(profile="test", config_hash="nothing", engine="open3d", tables=roots)
    assert write_report(other, tmp_path / "o2").data["header"]["kalman_config_hash"] == "newer"


class _Reader:
    """Poses along a curve and a few points per scan: what the map figure reads."""

    def __init__(self):
        self.points = np.random.default_rng(0).uniform(-20, 20, size=(500, 3))

    def pose(self, frame):
        T = np.eye(4)
        a = 0.1 * frame
        T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
        T[:2, 3] = [5 * frame, frame**1.5]
        return T

    def scan(self, frame):
        from neucov.datasets.reader import Scan

        return Scan(frame, self.points, np.zeros(len(self.points)))


def test_figures_have_their_names_and_read_the_per_frame_errors(report_tables, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    roots, _ = report_tables
    frames_root = tmp_path / "kalman"
    rows = [{"sequence": "00", "seed": 0, "strategy": s, "frame": f, "time_s": 0.1 * f,
             "x_m": 0.0, "y_m": 0.0, "z_m": 0.0, "error_m": e * (1 + f % 3)}
            for s, e in (("ground_truth", 0.0), ("fixed", 0.01), ("oracle", 0.005))
            for f in range(10)]  # fmt: skip
    (frames_root / KF_HASH).mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), frames_root / KF_HASH / "kf-00-frames.parquet")
    sources = _sources(roots, reader_for=lambda seq: _Reader(), frames_root=frames_root)
    rep = write_report(sources, tmp_path / "out")
    names = {p.name for p in rep.files}
    for name in ("covariance_along_drive.png", "ellipses_on_map.png", "error_over_time.png",
                 "ade_by_strategy.png", "kl_by_method.png"):  # fmt: skip
        assert name in names and (tmp_path / "out" / name).read_bytes()[:4] == b"\x89PNG"
        assert f"]({name})" in rep.markdown
    assert "magnified x" in rep.markdown
    from neucov.evaluation.report_figures import frame_series

    series = frame_series(frames_root, KF_HASH, "00", 0)
    assert list(series) == ["fixed", "oracle_own_map"]
    np.testing.assert_allclose(series["fixed"][1], [0.01 * (1 + f % 3) for f in range(10)])


def test_every_strategy_has_its_own_colour_and_line_style():
    names = [
        "icp_only", "fixed", "fixed_test_mean", "fixed_predicted", "untrained", "predicted",
        "predicted_uncalibrated", "oracle_own_map", "oracle_other_draws", "oracle_floor_x0.25",
        "oracle_floor_x4", "hessian", "censi", "hessian_icp", "censi_icp", "regrid_icp", "new_a",
        "new_b",
    ]  # fmt: skip
    assert set(STRATEGY_STYLES) <= set(names)
    styles = strategy_styles(names)
    assert len(set(styles.values())) == len(names)
    assert strategy_styles(["oracle"])["oracle"] == STRATEGY_STYLES["oracle_own_map"]
    # The same name keeps its style whatever else is drawn beside it.
    assert strategy_styles(["predicted", "new_a"])["predicted"] == styles["predicted"]


def test_the_report_command_writes_the_folder_from_the_catalogs_tables(tmp_path, monkeypatch):
    """`neucov report -p test`: the catalog's tables, the profile's hash, the default folder."""
    from typer.testing import CliRunner

    from neucov.flows.catalog import Catalog
    from neucov.flows.cli import app

    monkeypatch.delenv("NEUCOV_TABLES_ROOT", raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    catalog_file = Path(__file__).resolve().parents[1] / "data_catalog.yaml"
    catalog = Catalog.load(catalog_file, tmp_path)
    h = catalog.config("test").result_hash()
    rng = np.random.default_rng(3)
    rows = [{**_cov_row(f, "test" if f % 2 else "train", _spd(rng)), "config_hash": h}
            for f in range(6)]  # fmt: skip
    tables.write(catalog.table_uri("covariances"), "covariances",
                 tables.to_table("covariances", rows, "00"))  # fmt: skip
    for seq in ("00", "01"):
        kf = [_kf_row("fixed", 0.02, 0.03, nees=6.0), _kf_row("icp_only", 0.03, 0.04)]
        tables.write(catalog.table_uri("kf_results"), "kf_results",
                     tables.to_table("kf_results", kf, seq),
                     {"config_hash": KF_HASH,
                      "params": json.dumps({"covariance_config_hash": h})})  # fmt: skip
    result = CliRunner().invoke(
        app, ["--catalog", str(catalog_file), "--data-root", str(tmp_path), "report", "-p", "test"]
    )
    assert result.exit_code == 0, result.output
    folder = tmp_path / "reports" / "report"
    data = json.loads((folder / "report.json").read_text())
    assert data["header"]["covariance_config_hash"] == h
    assert data["header"]["kalman_config_hash"] == KF_HASH
    assert data["table3"]["strategies"]["fixed"]["n_drives"] == 2
    assert (folder / "covariance_along_drive.png").is_file()
    # No simulated sequence on disk: the map figure says why instead of failing the report.
    text = (folder / "report.md").read_text()
    assert "ellipses_on_map: not drawn, sequence 00 does not read" in text


def test_the_kalman_plots_write_the_per_frame_errors_the_report_reads(tmp_path):
    """plot_evaluation leaves each strategy's per-frame error beside its plots; read back by the
    report, it is |p_est - p_gt| of the poses (numpy), under the canonical names."""
    from neucov.evaluation.report_figures import frame_series
    from neucov.evaluation.sequence import SequenceEvaluation, StrategyResult
    from neucov.evaluation.trajectory_plots import plot_evaluation

    F = 12
    rng = np.random.default_rng(5)
    T_gt = np.tile(np.eye(4), (F, 1, 1))
    T_gt[:, 0, 3] = np.arange(F) * 1.5
    results = []
    for name in ("icp_only", "oracle"):
        poses = T_gt.copy()
        poses[:, :3, 3] += rng.normal(scale=0.02, size=(F, 3))
        C = np.tile(np.diag([1e-4] * 3 + [1e-6] * 3), (F, 1, 1))
        results.append(StrategyResult(name, poses, None, C, None, 0.0, 0.0))
    ev = SequenceEvaluation("07", np.arange(F), np.arange(F) * 0.1, T_gt, np.ones(F, bool),
                            tuple(results), "sim", "sim", "shared", 0.0, seed=2)  # fmt: skip
    plot_evaluation(ev, tmp_path / "kalman" / "h1" / "seed2")
    series = frame_series(tmp_path / "kalman", "h1", "07", 2)
    assert list(series) == ["icp_only", "oracle_own_map"]
    for (t, err), r in zip(series.values(), results, strict=True):
        np.testing.assert_allclose(t, np.arange(F) * 0.1)
        want = np.linalg.norm(r.poses[:, :3, 3] - T_gt[:, :3, 3], axis=1)
        np.testing.assert_allclose(err, want)
    assert frame_series(tmp_path / "kalman", "h1", "07", 0) == {}  # another seed's drive


def test_a_models_starting_point_is_its_own_kind_of_row():
    from neucov.evaluation.report_tables import table2_rows
    from neucov.learning.scoring import untrained_label

    rng = np.random.default_rng(0)
    A = rng.standard_normal((4, 6, 6)) * 0.01
    Y = A @ A.transpose(0, 2, 1) + 1e-4 * np.eye(6)
    rows = table2_rows(Y, {"hybrid": Y, untrained_label("hybrid"): 2 * Y}, {})
    assert [(r["method"], r["kind"]) for r in rows] == [
        ("hybrid", "model"),
        ("hybrid, untrained starting point", "untrained"),
    ]
    # 2 Y against Y: 0.5 (6 / 2 - 6 + 6 ln 2) without the floor, a little less with it.
    assert 0 < rows[1]["kl_target_mean"] < 0.5 * (3 - 6 + 6 * math.log(2)) + 1e-9


def test_the_readme_block_is_the_reports_summary_and_rewrites_only_its_block(
    report_tables, tmp_path
):
    from neucov.errors import DataError
    from neucov.evaluation.report_build import SUMMARY_BEGIN, SUMMARY_END, splice_summary

    roots, _ = report_tables
    rep = write_report(_sources(roots), tmp_path / "out")
    summary = (tmp_path / "out" / "summary.md").read_text()
    t3 = rep.data["table3"]["strategies"]
    ade = t3["predicted"]["ade_m"]
    # The summary's numbers are the report's: Table 3's ADE in cm and Table 2's medians.
    assert f"{100 * ade['mean']:.3f} [{100 * ade['ci95_low']:.3f}, " in summary
    assert rep.data["header"]["covariance_config_hash"] in summary
    assert "FDE" not in summary.split("\n\n")[2]  # the table header has no FDE column
    for r in rep.data["table2"]["rows"]:
        assert f"| {r['method']} | {r['kind']} |" in summary
    readme = tmp_path / "README.md"
    block = f"{SUMMARY_BEGIN}\nold numbers\n{SUMMARY_END}"
    readme.write_text(f"# Title\n\nbefore\n\n{block}\n\nafter\n")
    splice_summary(readme, rep.data)
    text = readme.read_text()
    assert "old numbers" not in text and summary.strip() in text
    assert text.startswith("# Title\n\nbefore\n\n") and text.endswith(f"{SUMMARY_END}\n\nafter\n")
    splice_summary(readme, rep.data)
    assert readme.read_text() == text  # idempotent
    bare = tmp_path / "NOTES.md"
    bare.write_text("no block here\n")
    with pytest.raises(DataError, match="results:begin") as err:
        splice_summary(bare, rep.data)
    assert "NOTES.md" in str(err.value)


def test_commit_label_marks_uncommitted_changes_and_shortens_only_a_git_commit():
    from neucov.evaluation.report_header import commit_label

    git = {"commit": "0123456789abcdef", "source": "git", "dirty": True}
    assert commit_label(git) == "0123456789abcdef (with uncommitted changes)"
    assert commit_label(git, short=True) == "0123456 (with uncommitted changes)"
    package = {"commit": "neucov 1.2.3", "source": "package", "dirty": False}
    assert commit_label(package, short=True) == "neucov 1.2.3"


def test_a_result_file_is_its_header_taken_before_the_run_then_its_body(tmp_path, monkeypatch):
    """The commit is read when the header is made: a tree that changes during the run (a result
    file rewritten in place) does not mark the result's code as uncommitted."""
    import json

    from neucov.evaluation import report_header

    versions = iter([{"commit": "abc", "source": "git", "dirty": False}])
    monkeypatch.setattr(report_header, "code_version", lambda: next(versions))
    header = report_header.result_header("scripts/x.py", "a measurement", "h1")
    out = report_header.write_result(tmp_path / "r.json", header, 12.34, rows=[1, 2])
    record = json.loads(out.read_text())
    assert list(record)[:7] == ["what", "script", "config_hash", "commit", "date", "machine",
                                "seconds"]  # fmt: skip
    assert record["commit"] == "abc" and record["seconds"] == 12.3 and record["rows"] == [1, 2]
    assert record["config_hash"] == "h1" and record["script"] == "scripts/x.py"
