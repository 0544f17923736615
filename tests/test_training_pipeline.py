"""Acceptance, end to end on a simulated drive with degenerate stretches (tunnel, open field)
and well-constrained streets: covariances -> small Cylinder3D -> MLflow -> evaluation.

The trained model must beat the training set's mean covariance in KL on the test split, and
the model loaded back from the registry must reproduce the test metrics logged with its run.
"""

from __future__ import annotations

import tempfile

import mlflow
import numpy as np
import pytest
import torch
from reference_kl import kl_reference

from neucov.flows.spec import RunSpec
from neucov.flows.tracking import scans_frame, track_pretraining, track_training
from neucov.flows.train import table2
from neucov.generation import job as generate
from neucov.learning.trainset import load_targets
from neucov.sim import SimConfig, simulate_sequence

pytestmark = pytest.mark.slow

DATA = {
    "local_map": {"n_prev": 6, "n_next": 3, "map_voxel_m": 1.0, "scan_voxel_m": 0.5,
                  "edge_policy": "partial"},
    "perturbation": {"n_trials": 12},
    "icp": {"max_iterations": 20},
    "split": {"n_train": 30, "n_val": 8, "n_test": 10},
    "generation": {"shard_size": 50, "task_runner": "sequential"},
}  # fmt: skip
SMALL = {"model": {"size": "small", "covariance_from": "bottleneck", "scan_voxel_m": 0.5},
         "train": {"epochs": 4, "batch_size": 8, "lr": 3e-3, "num_threads": 1}}  # fmt: skip


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """100 scans at 2 Hz, 10 m/s (street, tunnel, turn, field) and 48 covariances."""
    from pathlib import Path

    from neucov.flows.catalog import Catalog

    REPO = Path(__file__).resolve().parents[1]

    base = tmp_path_factory.mktemp("training")
    simulate_sequence(base / "sim", "00", SimConfig(n_scans=100, seed=0, scan_rate_hz=2.0,
                      speed_mps=10.0, n_beams=32, n_azimuth=512))  # fmt: skip
    text = (REPO / "data_catalog.yaml").read_text()
    (base / "catalog.yaml").write_text(text.replace("path: ${data_root}/sim", f"path: {base}/sim"))
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("MLFLOW_TRACKING_URI", raising=False)
        catalog = Catalog.load(base / "catalog.yaml", base / "data")
        cfg = catalog.config("test", DATA)
        reader = catalog.open_sequence("sim", "00")
        cands = {"00": generate.candidate_frames(reader, None, 6, 3, "partial")}
        shards, counts = generate.plan_generation(cands, cfg)
        roots = {n: catalog.path(n) for n in generate.TABLES}
        for shard in shards:
            generate.process_shard(reader, shard, cfg, roots)
        assert counts == {"train": 30, "val": 8, "test": 10}
        yield catalog, cfg


@pytest.fixture(scope="module")
def small_run(world):
    catalog, cfg = world
    torch.set_num_threads(1)
    run = track_training(catalog, catalog.config("test", {**DATA, **SMALL}))
    return run


def test_small_cylinder3d_beats_the_mean_covariance(world, small_run):
    from neucov.learning.fit import load_data

    catalog, cfg = world
    data = load_data(catalog.store(), lambda s: catalog.open_sequence("sim", s), cfg)
    Y_train, Y_test = data["train"].Y, data["test"].Y
    # The baseline with torch.distributions' KL (a second implementation), after
    # the regularisation neucov.learning.loss documents: most 12-trial targets here are singular
    # (trials that end in the same minimum agree to 1e-11 m), so the KL is huge for every
    # method and the jitter 1e-12 * mean variance sets its scale.
    eps = 1e-12 * np.diagonal(Y_test, axis1=1, axis2=2).mean(1) + 1e-18
    Y_reg = Y_test + eps[:, None, None] * np.eye(6)
    mean = np.broadcast_to(Y_train.mean(0), Y_test.shape)
    mean_kl = float(np.mean(kl_reference(mean + 1e-30 * np.eye(6), Y_reg)))
    print(
        f"test KL: small Cylinder3D {small_run.trained.test.kl:.4g}, mean covariance {mean_kl:.4g}"
    )
    assert small_run.trained.test.kl < mean_kl
    assert small_run.champion and small_run.version == "1"
    assert len(small_run.trained.history) == 4 and small_run.trained.skipped == {
        "train": 0,
        "val": 0,
        "test": 0,
    }


def test_registered_model_reproduces_the_logged_test_metrics(world, small_run):
    import mlflow
    from mlflow import MlflowClient

    from neucov.learning.fit import load_data

    catalog, cfg = world
    client = MlflowClient()
    run = client.get_run(small_run.run_id)
    model = mlflow.pyfunc.load_model("models:/neucov-covariance-scan@champion")
    data = load_data(catalog.store(), lambda s: catalog.open_sequence("sim", s), cfg)
    test = data["test"]
    raw = [store_scan(catalog, t) for t in test.targets]
    Y_hat = np.asarray(model.predict(scans_frame(raw))).reshape(-1, 6, 6)
    from neucov.learning.inference import metrics_of

    m = metrics_of(Y_hat, test.Y)
    # neucov's own loader (model.json + weights.pt, no code of the folder run) predicts the same.
    from neucov.flows import tracking

    safe = tracking.load_scan_model("models:/neucov-covariance-scan@champion", catalog)
    Y_safe = safe.predict(raw)
    assert np.all(np.abs(Y_safe - Y_hat) <= 1e-6 * np.abs(Y_hat).max(axis=(1, 2), keepdims=True))
    logged = run.data.metrics
    assert m.kl == pytest.approx(logged["test_kl"], rel=1e-6)
    assert m.mae_upper == pytest.approx(logged["test_mae"], rel=1e-6)
    assert m.mae_yaw == pytest.approx(logged["test_mae_yaw"], rel=1e-6)
    # What the run holds: flattened config, its hash, per-epoch metrics, artifacts, system.
    assert run.data.params["train.lr"] == "0.003" and run.data.params["model.size"] == "small"
    assert len(run.data.tags["neucov.config_hash"]) == 16
    assert len(client.get_metric_history(run.info.run_id, "val_kl")) == 4
    assert any(k.startswith("system/") for k in logged), sorted(logged)
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    plots = {a.path for a in client.list_artifacts(run.info.run_id, "plots")}
    assert "config.json" in artifacts
    assert plots == {"plots/variance_test.png", "plots/ellipses_val.png"}


def store_scan(catalog, target):
    scan = catalog.open_sequence("sim", target.sequence).scan(target.frame)
    return scan.points_velo, scan.reflectance


def test_pretrained_run_champion_evaluation_and_predictor(world, small_run):
    from mlflow import MlflowClient

    from neucov.sql import connect

    catalog, cfg = world
    tiny = {"train": {"epochs": 1, "pretrain_epochs": 1, "num_threads": 1}}
    pre = track_pretraining(catalog, catalog.config("test", {**DATA, **tiny}))
    # Val and test frames are held out, and so are the scans of their local-map windows.
    held = (
        load_targets(catalog.store(), "val", cfg.result_hash(), "open3d")[0]
        + load_targets(catalog.store(), "test", cfg.result_hash(), "open3d")[0]
    )
    window = {t.frame + d for t in held for d in range(-6, 3 + 1)}
    assert pre.n_train + pre.n_val == len(set(range(100)) - window)
    assert pre.n_train + pre.n_val < 100 - 18
    assert np.isfinite(pre.history[0]["pretrain_val_miou"])
    warm_cfg = catalog.config(
        "test", {**DATA, "train": {**tiny["train"], "init_from": pre.model_uri}}
    )
    # As in a new process (`neucov pretrain`, then `neucov train --init-from`): MLflow points
    # elsewhere until the training call points it at the catalog's store.
    mlflow.set_tracking_uri(f"sqlite:///{tempfile.mkdtemp()}/elsewhere.db")
    warm = track_training(catalog, warm_cfg)
    assert warm.trained.variant == "cylinder3d-pretrained" and warm.version == "2"
    assert warm.trained.warm_start.loaded and warm.trained.warm_start.missing == ()
    # The alias points at the version with the lowest validation KL of the two.
    client = MlflowClient()
    kls = {
        v.version: client.get_run(v.run_id).data.metrics["best_val_kl"]
        for v in client.search_model_versions("name = 'neucov-covariance-scan'")
    }
    kls = {str(v): kl for v, kl in kls.items()}
    champion = str(client.get_model_version_by_alias("neucov-covariance-scan", "champion").version)
    assert champion == min(kls, key=kls.get), kls
    assert warm.champion == (champion == "2")

    ev = table2(catalog, cfg)
    methods = [r.method for r in ev.rows]
    # Each model's starting point stands right after it, so training's gain is visible.
    assert methods[:4] == [
        "Cylinder3D", "Cylinder3D, untrained starting point",
        "Cylinder3D pretrained", "Cylinder3D pretrained, untrained starting point",
    ]  # fmt: skip
    assert methods[4:9] == [
        "mean covariance (train)", "Hessian at the ICP result", "Censi at the ICP result",
        "Hessian at ground truth", "Censi at ground truth",
    ]  # fmt: skip
    assert methods[9].startswith("Hessian at the ICP result x ")
    assert methods[10].startswith("Censi at the ICP result x ")
    assert methods[11:] == ["zero (the floor alone)", "noise reference (MC half vs half)"]
    by_name = {r.method: r for r in ev.rows}
    untrained = by_name["Cylinder3D, untrained starting point"]
    assert untrained.kind == "untrained" and untrained.model_uri is None  # no metrics logged on it
    assert untrained.n_scans == by_name["Cylinder3D"].n_scans
    assert untrained.kl != pytest.approx(by_name["Cylinder3D"].kl, rel=1e-6)
    noise = by_name["noise reference (MC half vs half)"]
    assert noise.kind == "reference" and np.isfinite(noise.kl_median) and noise.n_scans == 10
    assert "| method | KL median | KL mean | bare KL median |" in ev.markdown
    assert by_name["Cylinder3D"].kl == pytest.approx(small_run.trained.test.kl, rel=1e-6)
    assert by_name["Cylinder3D"].paper_kl == 6.612
    assert "| Cylinder3D pretrained |" in ev.markdown
    print(ev.markdown)
    test_targets, _ = load_targets(catalog.store(), "test", cfg.result_hash(), "open3d")
    eig = [np.linalg.eigvalsh(t.Y) for t in test_targets]
    assert ev.n_singular_targets == sum(e[0] < 1e-12 * e[-1] for e in eig)
    con = connect({"predictions": catalog.path("predictions")})
    rows = con.sql("SELECT model_name, frame, cov FROM predictions ORDER BY frame").fetchall()
    # Two models and their two starting points, ten test scans each.
    assert len(rows) == 40 and len(ev.prediction_files) == 4
    initial = con.execute(
        "SELECT count(*) FROM predictions WHERE model_uri LIKE '%#untrained' "
        "AND model_name LIKE '%, untrained starting point'"
    ).fetchone()[0]
    assert initial == 20
    # The Kalman stage's predictor gives what the champion predicts for those frames.
    frames = [f for name, f, _ in rows if name == "cylinder3d"]
    from neucov.flows import tracking
    from neucov.learning import SequencePredictor

    model = tracking.load_scan_model(tracking.registered_model_uri(catalog))
    predictor = SequencePredictor(model, lambda s: catalog.open_sequence("sim", s))
    assert predictor.regime == "paper"  # recorded with the run, checked by the Kalman stage
    Y = predictor.predict("00", frames)
    champion_name = "cylinder3d" if champion == "1" else "cylinder3d-pretrained"
    expected = np.stack([np.reshape(c, (6, 6)) for n, _, c in rows if n == champion_name])
    assert Y.shape == (10, 6, 6)
    np.testing.assert_allclose(Y, expected, rtol=1e-6)


def test_the_baselines_come_from_the_training_rows_that_are_named(world):
    """More held-out sequences for trained models are scored against the baselines of the
    models' own training rows (another config hash), never fitted on the test rows."""
    from neucov.errors import DataError
    from neucov.learning.scoring import evaluate_model

    catalog, cfg = world
    store, h = catalog.store(), cfg.result_hash()

    def reader_for(sequence):
        return catalog.open_sequence("sim", sequence)

    with pytest.raises(DataError, match="no training rows for config hash 0123456789abcdef"):
        evaluate_model(
            store, reader_for, cfg, {}, write=False, train_config_hash="0123456789abcdef"
        )
    ev = evaluate_model(store, reader_for, cfg, {}, write=False, train_config_hash=h)
    train = np.stack([t.Y for t in load_targets(store, "train", h, "open3d")[0]])
    test = np.stack([t.Y for t in load_targets(store, "test", h, "open3d")[0]])
    mean_row = next(r for r in ev.rows if r.method == "mean covariance (train)")
    # Table 2's KL floors both sides with diag((1 mm)^2, (0.1 mrad)^2) (neucov.learning.loss).
    floor = np.diag([1e-6] * 3 + [1e-8] * 3)
    expected = kl_reference(train.mean(axis=0) + floor, test + floor)
    assert mean_row.kl == pytest.approx(float(np.mean(expected)), rel=1e-6)


def test_train_flow_body_calls_the_library(world):
    """The flow's body (without the Prefect engine) trains, logs and registers a model."""
    from neucov.flows.train import train_covariance_model as train_flow

    catalog, _ = world
    spec = RunSpec(
        catalog_file=str(catalog.file),
        data_root=str(catalog.path("checkpoints").parent),
        profile="test",
        overrides={**DATA, "train": {"epochs": 1, "num_threads": 1}},
    )
    out = train_flow.fn(spec=spec, run_name="flow-run")
    assert out["model_uri"].startswith("models:/") and np.isfinite(out["test_kl"])
    assert (catalog.path("checkpoints") / "flow-run" / "last.pt").is_file()


def test_the_run_names_its_table_version_and_that_version_reads_the_same_training_set(
    world, small_run
):
    import datetime as dt

    from mlflow import MlflowClient

    from neucov import tables
    from neucov.learning.fit import load_data

    catalog, cfg = world
    run = MlflowClient().get_run(small_run.run_id)
    (inp,) = run.inputs.dataset_inputs
    source = __import__("json").loads(inp.dataset.source)
    version = int(run.data.tags["neucov.table_version"])
    assert inp.dataset.source_type == "delta_table" and source["delta_table_version"] == version
    assert source["path"] == catalog.table_uri("covariances")
    before = load_data(catalog.store(), lambda s: catalog.open_sequence("sim", s), cfg)
    # More scans arrive later: a new training row for the same configuration.
    root = catalog.table_uri("covariances")
    rows = tables.read(root, "covariances").to_pylist()
    row, present = rows[0], {r["frame"] for r in rows}
    new_frame = min(set(range(100)) - present)  # a scan on disk without a row yet
    row.update(frame=new_frame, split="train", created_at=dt.datetime.now(dt.UTC))
    del row["sequence"]
    tables.write(root, "covariances", tables.to_table("covariances", [row], "00"))
    pinned = catalog.config("test", {**DATA, "train": {"table_version": version}})
    again, newest = (
        load_data(catalog.store(), lambda s: catalog.open_sequence("sim", s), pinned),
        load_data(catalog.store(), lambda s: catalog.open_sequence("sim", s), cfg),
    )
    key = [(t.sequence, t.frame) for t in before["train"].targets]
    assert [(t.sequence, t.frame) for t in again["train"].targets] == key
    assert np.array_equal(again["train"].Y, before["train"].Y)
    assert len(newest["train"]) == len(key) + 1 and newest.table_version > version


def test_the_hybrid_trains_and_is_scored_on_the_closed_form_at_the_icp_result(world):
    from neucov.flows import tracking
    from neucov.learning.fit import load_data

    catalog, cfg = world
    hybrid_cfg = catalog.config(
        "test",
        {
            **DATA,
            "model": {"size": "tiny", "scan_voxel_m": 0.5, "closed_form_input": "hessian"},
            "train": {"epochs": 2, "num_threads": 1},
        },
    )
    data = load_data(catalog.store(), lambda s: catalog.open_sequence("sim", s), hybrid_cfg)
    test = data["test"]
    at_icp = np.stack([t.Y_hessian_icp for t in test.targets])
    at_truth = np.stack([t.Y_hessian for t in test.targets])
    np.testing.assert_array_equal(test.C, at_icp)
    assert not np.allclose(test.C, at_truth, rtol=1e-6, atol=0)
    run = track_training(catalog, hybrid_cfg)
    assert run.trained.variant == "cylinder3d-hybrid"
    model = tracking.load_scan_model(run.model_uri)
    assert model.closed_form_input == "hessian"
    raw = [store_scan(catalog, t) for t in test.targets]
    np.testing.assert_allclose(
        model.predict(raw, test.C), run.trained.Y_test, rtol=1e-5, atol=1e-10
    )
    with pytest.raises(Exception, match="closed_form"):
        model.predict(raw)
    ev = table2(catalog, hybrid_cfg)
    by_name = {r.method: r for r in ev.rows}
    assert by_name["Cylinder3D hybrid"].kl == pytest.approx(run.trained.test.kl, rel=1e-6)
    assert by_name["Hessian at the ICP result"].kind == "baseline"
    assert by_name["Hessian at ground truth"].kind == "reference"
