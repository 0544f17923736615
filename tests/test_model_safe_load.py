"""A logged covariance model loads from its model.json + weights.pt alone (no code of the folder
runs) and predicts what its MLflow pyfunc predicts; each variant has its own registered name
and signature; the scan-only champion loads by name in a fresh process outside the checkout."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import mlflow
import numpy as np
import pytest
import torch

from neucov.config import ModelConfig
from neucov.flows import tracking
from neucov.learning.data import ScanPreparer
from neucov.learning.model import build_model

FRAMES = (3, 9, 20)
PREPARER = ScanPreparer(0.8)


def _model(closed_form_input: str):
    """A tiny network with weights moved off their initialisation (seeded)."""
    torch.manual_seed(1)
    cfg = ModelConfig(
        size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8,
        closed_form_input=closed_form_input,
    )  # fmt: skip
    model = build_model(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * torch.randn_like(p))
    model.head.set_axis_scale(torch.tensor([0.1, 0.1, 0.01, 0.001, 0.001, 0.01]))
    return model


@pytest.fixture(scope="module")
def registry(tmp_path_factory, sim_root):
    """(catalog, {variant: (in-memory model, logged model)}, raw scans) on a SQLite store."""
    from neucov.datasets import open_sequence
    from neucov.flows.catalog import Catalog

    tmp = tmp_path_factory.mktemp("registry")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        catalog = Catalog.load(None, tmp / "data")
        mlflow.set_tracking_uri(uri)
        exp = mlflow.create_experiment("e", artifact_location=(tmp / "art").as_uri())
        cfg = catalog.config("test")
        models = {}
        for variant, cf in (("scan", "none"), ("hybrid", "hessian")):
            model = _model(cf)
            with mlflow.start_run(experiment_id=exp):
                logged = tracking.log_covariance_model(
                    model, PREPARER, tracking.registered_name(catalog, variant),
                    settings=tracking.model_settings(cfg),
                )  # fmt: skip
            tracking.promote_if_better(
                logged.name, "champion", logged.version, 1.0, tracking.model_data_key(cfg)
            )
            models[variant] = (model, logged)
        reader = open_sequence("kitti_odometry", sim_root, "00")
        raw = [(s.points_velo, s.reflectance) for s in (reader.scan(f) for f in FRAMES)]
        yield catalog, models, raw, tmp, uri
    mlflow.set_tracking_uri(None)


def _closed_forms(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(n, 6, 6)) * np.array([0.05, 0.05, 0.05, 0.002, 0.002, 0.002])
    return A @ np.swapaxes(A, 1, 2) + 1e-8 * np.eye(6)


@pytest.mark.parametrize("variant", ["scan", "hybrid"])
def test_the_safe_loader_predicts_what_the_pyfunc_and_the_network_predict(registry, variant):
    from neucov.learning.inference import predict_covariances

    catalog, models, raw, _, _ = registry
    model, logged = models[variant]
    C = _closed_forms(len(raw)) if variant == "hybrid" else None
    safe = tracking.load_scan_model(f"models:/{logged.name}@champion", catalog)
    assert safe.closed_form_input == ("hessian" if variant == "hybrid" else None)
    recorded = safe.settings["local_map"]["scan_voxel_m"]
    assert recorded == catalog.config("test").local_map.scan_voxel_m
    Y_safe = safe.predict(raw, C)
    pyfunc = mlflow.pyfunc.load_model(f"models:/{logged.name}@champion")
    Y_pyfunc = np.asarray(pyfunc.predict(tracking.scans_frame(raw, C))).reshape(-1, 6, 6)
    scale = np.abs(Y_pyfunc).max(axis=(1, 2), keepdims=True)
    assert np.all(np.abs(Y_safe - Y_pyfunc) <= 1e-6 * scale)
    # The network in memory (a second path: no file at all) agrees to float32 batching noise.
    direct = predict_covariances(model, [PREPARER(*r) for r in raw], 8, C)
    d = np.sqrt(np.diagonal(direct, axis1=1, axis2=2))
    assert np.all(np.abs(Y_safe - direct) <= 1e-5 * d[:, :, None] * d[:, None, :])
    assert not np.allclose(Y_safe[0], Y_safe[1])  # the scans differ, so do the covariances


def test_the_weights_file_is_tensors_only_and_model_json_describes_the_network(registry):
    catalog, models, _, _, _ = registry
    with tracking.model_folder(f"models:/{models['hybrid'][1].name}@champion") as folder:
        description = json.loads((folder / "artifacts" / "model.json").read_text())
        state = torch.load(folder / "artifacts" / "weights.pt", weights_only=True)
    assert not folder.exists()  # the download is removed once read
    assert description["variant"] == "hybrid" and description["closed_form_input"] == "hessian"
    assert description["network"]["backbone"] == "cylinder3d"
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    assert set(state) == set(models["hybrid"][0].state_dict())


def test_each_variant_has_its_name_champion_and_exact_signature(registry):
    from mlflow.exceptions import MlflowException

    catalog, models, raw, _, _ = registry
    client = mlflow.MlflowClient()
    cfg = catalog.config("test")
    names = catalog.entry("covariance_model").get("names")
    per_data = tracking.champion_alias("champion", tracking.model_data_key(cfg))
    assert per_data == f"champion-{cfg.result_hash()[:8]}"
    for variant, (_, logged) in models.items():
        assert logged.name == names[variant]
        assert str(client.get_model_version_by_alias(logged.name, "champion").version) == "1"
        assert str(client.get_model_version_by_alias(logged.name, per_data).version) == "1"
        schema = mlflow.models.get_model_info(logged.model_uri).signature.inputs
        required = {c.name for c in schema.inputs if c.required}
        assert required == ({"points", "closed_form"} if variant == "hybrid" else {"points"})
    # The hybrid's signature refuses a scan alone before the model runs.
    hybrid = mlflow.pyfunc.load_model(models["hybrid"][1].model_uri)
    with pytest.raises(MlflowException, match="closed_form"):
        hybrid.predict(tracking.scans_frame(raw))


def test_the_hybrid_pyfunc_computes_its_closed_form_from_the_map(registry, sim_root):
    import pandas as pd

    from neucov.datasets import open_sequence
    from neucov.generation.localmap import LocalMapConfig
    from neucov.icp.engine import IcpConfig
    from neucov.lie import se3_exp
    from neucov.predict import predict_covariance

    catalog, models, _, _, _ = registry
    cfg = catalog.config("test")
    reader = open_sequence("kitti_odometry", sim_root, "00")
    frame = 15
    map_world = np.vstack(
        [
            reader.scan(f).points_velo @ reader.pose(f)[:3, :3].T + reader.pose(f)[:3, 3]
            for f in (11, 12, 13, 14, 16, 17)
        ]
    )
    T_init = reader.pose(frame) @ se3_exp(np.array([0.2, -0.1, 0.0, 0.0, 0.0, 0.02]))
    scan = reader.scan(frame)
    pyfunc = mlflow.pyfunc.load_model(models["hybrid"][1].model_uri)
    frame_in = pd.DataFrame(
        {
            "points": [scan.points_velo.reshape(-1)],
            "reflectance": [scan.reflectance],
            "closed_form": [np.zeros(0)],
            "map_points": [map_world.reshape(-1)],
            "T_world_scan_init": [T_init.reshape(-1)],
        }
    )
    Y_pyfunc = np.asarray(pyfunc.predict(frame_in)).reshape(6, 6)
    safe = tracking.load_scan_model(models["hybrid"][1].model_uri, catalog)
    result = predict_covariance(
        scan.points_velo, map_world, T_init, safe, IcpConfig(**cfg.icp.model_dump()),
        LocalMapConfig(**cfg.local_map.model_dump()), reflectance=scan.reflectance,
    )  # fmt: skip
    assert np.all(np.abs(Y_pyfunc - result.cov_model) <= 1e-6 * np.abs(result.cov_model).max())
    # The closed form it used is the one at the ICP result: the model given it directly agrees.
    direct = safe.predict([(scan.points_velo, scan.reflectance)], result.cov_hessian[None])[0]
    np.testing.assert_allclose(direct, result.cov_model, rtol=1e-9, atol=0)


def test_the_scan_champion_predicts_from_a_scan_alone_in_a_fresh_process(registry, sim_root):
    catalog, models, raw, tmp, uri = registry
    name = models["scan"][1].name
    safe = tracking.load_scan_model(f"models:/{name}@champion", catalog)
    expected = safe.predict(raw[:1])[0]
    scan_file = tmp / "scan.npy"
    np.save(scan_file, raw[0][0])
    outside = tmp / "elsewhere"
    outside.mkdir()
    code = (
        "import json, sys, numpy as np, pandas as pd, mlflow\n"
        f"m = mlflow.pyfunc.load_model('models:/{name}@champion')\n"
        "points = np.load(sys.argv[1])\n"
        "y = m.predict(pd.DataFrame({'points': [points.reshape(-1)]}))\n"
        "import neucov\n"
        "print(json.dumps({'y': np.asarray(y).tolist(), 'neucov': neucov.__file__}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    env["MLFLOW_TRACKING_URI"] = uri
    run = subprocess.run(
        [sys.executable, "-c", code, str(scan_file)],
        capture_output=True, text=True, timeout=300, check=False, cwd=outside, env=env,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    checkout = Path(__file__).resolve().parents[1]
    assert not Path(out["neucov"]).resolve().is_relative_to(checkout), out["neucov"]
    y = np.asarray(out["y"]).reshape(6, 6)
    assert np.all(np.abs(y - expected) <= 1e-6 * np.abs(expected).max())
