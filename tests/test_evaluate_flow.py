"""The evaluate_kalman flow end to end: catalog -> filters -> kf_results, plots, MLflow run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_evaluation import BrokenPredictor, TablePredictor

from neucov import tables
from neucov.flows.spec import RunSpec
from neucov.generation import job as generate
from neucov.sql import connect

pytestmark = pytest.mark.slow

FRAMES = (44, 54)


@pytest.fixture
def catalog(catalog_for, tmp_path):
    from neucov.sim import SimConfig, simulate_sequence

    sim = tmp_path / "sim"
    settings = SimConfig(n_scans=60, scan_rate_hz=2.0, speed_mps=10.0, n_beams=32, n_azimuth=512)
    simulate_sequence(sim, "00", settings)
    catalog = catalog_for(sim, tmp_path / "data")
    cfg = catalog.config("test")
    reader = catalog.open_sequence("sim", "00")
    frames = tuple(range(FRAMES[0], FRAMES[1] + 1))
    generate.process_shard(
        reader,
        # Three training rows: the deployable fixed covariance is their mean.
        generate.Shard("00", frames, ("train",) * 3 + ("test",) * (len(frames) - 3)),
        cfg,
        {name: catalog.path(name) for name in generate.TABLES},
    )
    return catalog


def test_flow_writes_rows_plots_and_an_mlflow_run_and_nothing_when_it_fails(
    prefect_harness, catalog, tmp_path
):
    import mlflow

    from neucov.flows.evaluate import evaluate_kalman

    spec = RunSpec(catalog_file=str(catalog.file), data_root=str(tmp_path / "data"), profile="test")
    kw = dict(spec=spec, sequences=["00"], frame_ranges={"00": FRAMES})
    cfg = catalog.config("test")
    predictor = TablePredictor(catalog.path("covariances"), cfg.result_hash(), cfg.icp.engine)
    rows = evaluate_kalman(**kw, predictor=predictor)
    assert [r["strategy"] for r in rows] == ["icp_only", *cfg.kalman.strategies]
    by = {r["strategy"]: r for r in rows}
    assert by["predicted"]["ade_m"] == by["oracle_own_map"]["ade_m"]
    assert by["icp_only"]["ade_m"] < 0.05 and np.isnan(by["icp_only"]["nees_mean"])

    kf_root = catalog.path("kf_results")
    assert tables.history(kf_root)[0]["config_hash"] == rows[0]["config_hash"]
    kf_version = tables.version(kf_root)
    con = connect({"kf_results": catalog.path("kf_results")})
    stored = con.sql(
        "SELECT strategy, ade_m, imu_source, measurement_mode, skipped_reason, n_measured "
        "FROM kf_results ORDER BY strategy"
    ).fetchall()
    assert {r[0]: r[1] for r in stored} == pytest.approx(
        {s: r["ade_m"] for s, r in by.items()}, nan_ok=True
    )
    # Every row here is split "test" but three: oracle_other_draws (the test profile has one
    # map draw) and untrained (the table predictor has no initial state) are skipped.
    assert {s for s, r in by.items() if r["skipped_reason"]} == {"untrained", "oracle_other_draws"}
    assert {r[2:4] for r in stored} == {("reader simulated", "shared")}
    assert {r[0] for r in stored if r[4] is not None} == {"untrained", "oracle_other_draws"}
    assert all(0 < r[5] <= FRAMES[1] - FRAMES[0] + 1 for r in stored)

    reports = catalog.path("reports") / "kalman" / rows[0]["config_hash"]
    pngs = sorted(p.name for p in reports.glob("*.png"))
    assert "kf-00-trajectories.png" in pngs and "kf-00-ellipses-oracle_own_map.png" in pngs
    assert all((reports / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    assert "| 00 | ICP only |" in (reports / "table3.md").read_text()

    client = mlflow.MlflowClient(tracking_uri=catalog.tracking_uri)
    experiment = client.get_experiment_by_name("neucov-kalman")
    (run,) = client.search_runs([experiment.experiment_id])
    assert run.data.metrics["00.oracle_own_map.ade_m"] == pytest.approx(
        by["oracle_own_map"]["ade_m"]
    )
    assert run.data.params["kalman.measurement_mode"] == "shared"

    def listed(folder=None):
        return {a.path for a in client.list_artifacts(run.info.run_id, folder)}

    assert listed() == {"plots", "tables"}  # files in folders, never flat at the root
    assert "tables/table3.md" in listed("tables")
    assert "plots/kf-00-trajectories.png" in listed("plots")
    assert [d.dataset.name for d in run.inputs.dataset_inputs] == ["covariances"]

    # A failing predictor: a clear error, and nothing new on disk.
    before = sorted(p for p in tmp_path.joinpath("data").rglob("*") if p.is_file())
    with pytest.raises(Exception, match="predictor BrokenPredictor failed"):
        evaluate_kalman(**{**kw, "frame_ranges": {"00": (45, 54)}}, predictor=BrokenPredictor())
    after = sorted(p for p in tmp_path.joinpath("data").rglob("*") if p.is_file())
    assert [p for p in after if p not in before and "mlflow" not in p.name] == []
    assert tables.version(kf_root) == kf_version
    assert tables.read(kf_root, "kf_results").num_rows == len(rows)


def test_tuning_flow_writes_the_grid_and_logs_it(prefect_harness, catalog, tmp_path):
    import json

    import mlflow

    from neucov.flows.evaluate import tune_kalman

    spec = RunSpec(catalog_file=str(catalog.file), data_root=str(tmp_path / "data"), profile="test")
    result = tune_kalman(
        spec=spec, gyro_noise_radps=[0.003, 0.03], accel_noise_mps2=[0.1, 1.0], sequences=["00"]
    )
    grid = json.loads(Path(result["report"]).with_suffix(".json").read_text())
    fixed = {
        (p["gyro_noise_radps"], p["accel_noise_mps2"]): p["ade_m"]["fixed"]["00"]
        for p in grid["points"]
    }
    best = min(fixed, key=fixed.get)
    assert (result["gyro_noise_radps"], result["accel_noise_mps2"]) == best
    assert result["overrides"] == [
        f"kalman.gyro_noise_radps={best[0]:g}", f"kalman.accel_noise_mps2={best[1]:g}"
    ]  # fmt: skip
    assert "chosen by fixed" in result["markdown"]

    client = mlflow.MlflowClient(tracking_uri=catalog.tracking_uri)
    experiment = client.get_experiment_by_name("neucov-kalman")
    (run,) = client.search_runs([experiment.experiment_id])
    assert run.data.metrics["best.accel_noise_mps2"] == best[1]
    assert run.data.metrics[f"grid.{best[0]:g}_{best[1]:g}.fixed.ade_m"] == pytest.approx(
        fixed[best]
    )
    assert run.data.params["tuning.select"] == "fixed"
