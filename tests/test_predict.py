"""`neucov predict` and `neucov.predict.predict_covariance`: a scan and a map in, the ICP pose,
the closed forms at it and a model's covariance out; checked against the ground truth of a
simulated drive and of real KITTI, and against the closed forms the generation pipeline
computes in its own (reference-scan) frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from neucov.flows.cli import app
from neucov.generation.closed_forms import censi_covariance, hessian_covariance
from neucov.generation.localmap import LocalMapConfig, ProblemBuilder
from neucov.icp.engine import IcpConfig
from neucov.lie import se3_exp, se3_inv, se3_log
from neucov.predict import predict_covariance, prior_map_from_dataset

runner = CliRunner()
FRAME = 15
LOCAL_MAP = LocalMapConfig(n_prev=6, n_next=3, scan_voxel_m=0.3, edge_policy="partial")
#: A start 30 cm / 2 deg off the truth, the size of an IMU prediction after a bad second.
XI_START = np.array([0.25, -0.15, 0.05, 0.0, 0.01, np.deg2rad(2.0)])


def _pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    xi = se3_log(se3_inv(T_gt) @ T_est)
    return float(np.linalg.norm(xi[:3])), float(np.rad2deg(np.linalg.norm(xi[3:])))


@pytest.fixture(scope="module")
def sim(sim_root):
    from neucov.datasets import open_sequence

    reader = open_sequence("kitti_odometry", sim_root, "00")
    T_gt = reader.pose(FRAME)
    return reader, T_gt, T_gt @ se3_exp(XI_START)


def test_the_pose_is_recovered_and_the_closed_forms_are_generations_at_it(sim):
    reader, T_gt, T_init = sim
    prior = prior_map_from_dataset(reader, FRAME, LOCAL_MAP, seed=0)
    points = reader.scan(FRAME).points_velo
    result = predict_covariance(points, prior, T_init, icp=IcpConfig(), local_map=LOCAL_MAP)
    dt_m, dr_deg = _pose_error(result.T_world_scan, T_gt)
    assert dt_m < 0.05 and dr_deg < 0.3, (dt_m, dr_deg)
    assert _pose_error(T_init, T_gt)[0] > 0.25  # it did move
    assert result.cov_model is None and result.model_uri is None
    # Generation's problem for this frame lives in the reference scan's frame (truth = I): the
    # closed forms at the same relative pose must be the ones computed in the world frame.
    problem = ProblemBuilder(reader, LOCAL_MAP, 0).build(FRAME).problem
    T_local = se3_inv(T_gt) @ result.T_world_scan
    pairs = ((hessian_covariance, result.cov_hessian), (censi_covariance, result.cov_censi))
    for method, ours in pairs:
        reference = method(problem, T_local, IcpConfig().max_correspondence_m).cov
        np.testing.assert_allclose(ours, reference, rtol=1e-6, atol=1e-12 * np.abs(reference).max())
    assert np.all(np.linalg.eigvalsh(result.cov_hessian) > 0)


def test_cli_predict_on_a_map_file_prints_pose_and_closed_forms_and_says_no_model(sim, tmp_path):
    import open3d as o3d

    reader, T_gt, T_init = sim
    # The map file: the neighbours' raw points in the world frame (what a user's map holds).
    builder = ProblemBuilder(reader, LOCAL_MAP, 0)
    clouds = [
        reader.scan(f).points_velo @ reader.pose(f)[:3, :3].T + reader.pose(f)[:3, 3]
        for f in builder.neighbours(FRAME)
    ]
    map_path = tmp_path / "map.ply"
    o3d.io.write_point_cloud(
        str(map_path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(clouds)))
    )
    scan_path = tmp_path / "scan.npy"
    np.save(scan_path, reader.scan(FRAME).points_velo)
    pose = ",".join(f"{v:.12g}" for v in T_init.reshape(-1))
    args = ["predict", str(scan_path), "--map", str(map_path), "--init-pose", pose,
            "--profile", "test", "--set", "local_map.scan_voxel_m=0.3"]  # fmt: skip
    result = runner.invoke(app, [*args, "--format", "json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    T = np.asarray(payload["T_world_scan"])
    dt_m, dr_deg = _pose_error(T, T_gt)
    assert dt_m < 0.05 and dr_deg < 0.3, (dt_m, dr_deg)
    assert payload["cov_model"] is None
    cov = np.asarray(payload["cov_hessian"])
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T)
    table = runner.invoke(app, args)
    assert table.exit_code == 0, table.output
    assert "T_world_scan" in table.stdout and "closed form (Censi)" in table.stdout
    assert "model: none given" in table.stdout
    assert "[u; omega] = (x, y, z, roll, pitch, yaw), scan frame [m^2, rad^2]" in table.stdout


def test_a_bad_map_argument_is_one_line(tmp_path):
    scan = tmp_path / "scan.npy"
    np.save(scan, np.zeros((10, 3)))
    result = runner.invoke(app, ["predict", str(scan), "--map", "nothing-here"])
    assert result.exit_code == 2
    assert "not a file, and not DATASET:SEQUENCE:FRAME" in result.output
    assert "Traceback" not in result.output


@pytest.mark.kitti
def test_cli_predict_on_real_kitti_recovers_the_ground_truth_pose(
    kitti_root, tmp_path, monkeypatch
):
    from neucov.datasets import open_sequence

    monkeypatch.setenv("NEUCOV_KITTI_ROOT", str(kitti_root))
    monkeypatch.setenv("NEUCOV_DATA_ROOT", str(tmp_path / "data"))
    frame = 25
    reader = open_sequence("kitti_odometry", kitti_root, "00")
    T_gt = reader.pose(frame)  # T_world_velo from poses/00.txt and calib.txt
    T_init = T_gt @ se3_exp(XI_START)
    scan = kitti_root / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin"
    pose = ",".join(f"{v:.12g}" for v in T_init.reshape(-1))
    # The paper's map: the 20 previous and 10 next scans (frames 5-35 of the sample).
    result = runner.invoke(
        app,
        ["predict", str(scan), "--map", f"kitti:00:{frame}", "--init-pose", pose,
         "--profile", "paper", "--format", "json"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    T = np.asarray(payload["T_world_scan"])
    dt_m, dr_deg = _pose_error(T, T_gt)
    print(f"KITTI 00 frame {frame}: {dt_m * 100:.2f} cm, {dr_deg:.3f} deg from ground truth")
    # KITTI's ground truth is itself a few cm off (the map is built from it): the minimum ICP
    # reaches from the ground truth is 5.7 cm from it here. The start 30 cm / 2 deg off must
    # reach that same minimum, and both must sit within KITTI's accuracy of the truth.
    assert dt_m < 0.10 and dr_deg < 0.5, (dt_m, dr_deg)
    assert payload["map"] == f"00:{frame}"
    cfg_map = LocalMapConfig(n_prev=20, n_next=10, scan_voxel_m=0.1, edge_policy="skip")
    prior = prior_map_from_dataset(reader, frame, cfg_map, seed=0)
    from_truth = predict_covariance(reader.scan(frame).points_velo, prior, T_gt, local_map=cfg_map)
    assert _pose_error(T, from_truth.T_world_scan)[0] < 0.005
    np.testing.assert_allclose(
        np.asarray(payload["cov_hessian"]), from_truth.cov_hessian, rtol=0.05,
        atol=1e-3 * np.abs(from_truth.cov_hessian).max(),
    )  # fmt: skip


def test_cli_predict_with_a_hybrid_model_gives_its_covariance_at_the_icp_result(
    sim, tmp_path, monkeypatch
):
    """The hybrid's covariance from `neucov predict` is the model's at the closed form of the
    ICP result (the model given that closed form directly), from the model's recorded
    settings."""
    import mlflow
    import torch

    from neucov.config import ModelConfig
    from neucov.flows import tracking
    from neucov.flows.catalog import Catalog
    from neucov.learning.data import ScanPreparer
    from neucov.learning.model import build_model

    reader, T_gt, T_init = sim
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("NEUCOV_DATA_ROOT", str(tmp_path / "data"))
    catalog = Catalog.load(None, tmp_path / "data")
    cfg = catalog.config("test", {"local_map": {"scan_voxel_m": 0.3}})
    torch.manual_seed(0)
    model = build_model(
        ModelConfig(size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8,
                    closed_form_input="hessian")
    )  # fmt: skip
    mlflow.set_tracking_uri(uri)
    try:
        exp = mlflow.create_experiment("e", artifact_location=(tmp_path / "art").as_uri())
        with mlflow.start_run(experiment_id=exp):
            logged = tracking.log_covariance_model(
                model, ScanPreparer(0.8), None, settings=tracking.model_settings(cfg)
            )
        scan = reader.scan(FRAME)
        scan_path = tmp_path / "scan.npy"
        np.save(scan_path, np.column_stack([scan.points_velo, scan.reflectance]))
        map_path = tmp_path / "map.npy"
        builder = ProblemBuilder(reader, LOCAL_MAP, 0)
        np.save(map_path, np.vstack([
            reader.scan(f).points_velo @ reader.pose(f)[:3, :3].T + reader.pose(f)[:3, 3]
            for f in builder.neighbours(FRAME)
        ]))  # fmt: skip
        pose = ",".join(f"{v:.12g}" for v in T_init.reshape(-1))
        args = ["predict", str(scan_path), "--map", str(map_path), "--init-pose", pose,
                "--model-uri", logged.model_uri, "--format", "json"]  # fmt: skip
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        payload = json.loads(result.stdout)
        assert payload["variant"] == "hybrid"
        safe = tracking.load_scan_model(logged.model_uri)
        C = np.asarray(payload["cov_hessian"])[None]
        expected = safe.predict([(scan.points_velo, scan.reflectance)], C)[0]
        np.testing.assert_allclose(np.asarray(payload["cov_model"]), expected, rtol=1e-9)
        assert _pose_error(np.asarray(payload["T_world_scan"]), T_gt)[0] < 0.05
        table = runner.invoke(app, args[:-2])
        assert table.exit_code == 0, table.output
        assert f"model {logged.model_uri} (hybrid):" in table.stdout
    finally:
        mlflow.set_tracking_uri(None)
