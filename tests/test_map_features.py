"""The map-aware model's inputs: each scan point's features against its prior map at the ICP
result, checked against an independent brute-force numpy computation (never at ground truth),
the nearest neighbours against the project's exact grid search, the training set's features
against the trials table's own ICP result, and a tiny map-aware training run end to end."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.errors import DataError
from neucov.generation import ProblemBuilder
from neucov.generation import job as generate
from neucov.learning.map_features import PriorMap, map_features, rotate_map_features
from neucov.lie import se3_exp

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def brute_force(points_scan, map_points, map_normals, T, radius, clip):
    """The features by their definition, with a full distance matrix (no search structure)."""
    moved = points_scan @ T[:3, :3].T + T[:3, 3]
    D = np.linalg.norm(moved[:, None, :] - map_points[None, :, :], axis=2)
    j = D.argmin(axis=1)
    d = D[np.arange(len(moved)), j]
    n = map_normals[j]
    r = np.sum(n * (moved - map_points[j]), axis=1)
    n_scan = np.stack([T[:3, :3].T @ v for v in n])
    return np.column_stack((np.minimum(d, clip), np.clip(r, -clip, clip), n_scan, d <= radius))


def street(rng, n=1500):
    """A floor z = 0 and two walls x = 6, y = -4 (points and exact unit normals)."""
    floor = np.column_stack((rng.uniform(-10, 10, n), rng.uniform(-4, 8, n), np.zeros(n)))
    wall_x = np.column_stack(
        (np.full(n // 2, 6.0), rng.uniform(-4, 8, n // 2), rng.uniform(0, 4, n // 2))
    )
    wall_y = np.column_stack(
        (rng.uniform(-10, 6, n // 2), np.full(n // 2, -4.0), rng.uniform(0, 4, n // 2))
    )
    pts = np.vstack((floor, wall_x, wall_y))
    nrm = np.vstack(
        (
            np.tile([0, 0, 1.0], (n, 1)),
            np.tile([-1.0, 0, 0], (n // 2, 1)),
            np.tile([0, 1.0, 0], (n // 2, 1)),
        )
    )
    return pts, nrm


def test_features_are_those_at_the_icp_result_not_at_ground_truth():
    rng = np.random.default_rng(0)
    pts, nrm = street(rng)
    prior = PriorMap(pts, nrm)
    # The scan sees the street from the true pose (T_map_scan = identity) with centimetre noise.
    scan = pts[rng.choice(len(pts), 400, replace=False)] + rng.normal(0, 0.01, (400, 3))
    T_icp = se3_exp(np.array([0.12, -0.08, 0.05, 0.01, -0.02, 0.03]))
    F = map_features(scan, prior, T_icp, max_correspondence_m=1.0)
    expected = brute_force(scan, pts, nrm, T_icp, 1.0, 2.0)
    np.testing.assert_allclose(F, expected, atol=1e-12)
    at_gt = brute_force(scan, pts, nrm, np.eye(4), 1.0, 2.0)
    # At ground truth the residuals are the noise; at the ICP result they carry its error.
    assert np.abs(at_gt[:, 1]).mean() < 0.02 < np.abs(F[:, 1]).mean()
    assert not np.allclose(F[:, 2:5], at_gt[:, 2:5])
    # A point far from every map point is an outlier with its distance clipped.
    far = map_features(np.array([[0.0, 2.0, 30.0]]), prior, np.eye(4), 1.0)
    assert far[0, 5] == 0 and far[0, 0] == 2.0
    with pytest.raises(DataError, match="finite"):
        map_features(scan, prior, np.full((4, 4), np.nan), 1.0)


def test_nearest_neighbours_match_the_exact_grid_search():
    from neucov.icp.nn_grid import TorchGrid, build_grid

    rng = np.random.default_rng(1)
    pts, nrm = street(rng, 800)
    prior = PriorMap(pts, nrm)
    q = rng.uniform([-10, -4, -0.5], [6, 8, 4], size=(3000, 3))
    j, d = prior.nearest(q)
    D = np.linalg.norm(q[:, None] - pts[None], axis=2)
    np.testing.assert_allclose(d, D.min(axis=1), atol=1e-12)
    grid = TorchGrid(build_grid(pts, nrm, radius_m=1.0, backend="numpy"), torch.device("cpu"))
    gj, gd2 = grid.nearest(torch.as_tensor(q))
    within = gj.numpy() >= 0
    assert within.sum() > 1000 and np.all(d[~within] >= 1.0 - 1e-9)
    np.testing.assert_allclose(np.sqrt(gd2.numpy()[within]), d[within], atol=1e-9)


def test_the_augmentation_turns_normals_with_the_scan():
    rng = np.random.default_rng(2)
    pts, nrm = street(rng, 600)
    prior = PriorMap(pts, nrm)
    scan = pts[rng.choice(len(pts), 200, replace=False)]
    T_icp = se3_exp(np.array([0.05, 0.02, 0.0, 0.0, 0.0, 0.02]))
    # Moving the scan frame by T (the augmentation): scan' = T scan, and T_map_scan' = T_icp T^-1.
    T = se3_exp(np.array([1.5, -0.7, 0.0, 0.0, 0.0, 0.9]))
    moved = scan @ T[:3, :3].T + T[:3, 3]
    direct = map_features(moved, prior, T_icp @ np.linalg.inv(T), 1.0)
    turned = rotate_map_features(map_features(scan, prior, T_icp, 1.0), T[:3, :3])
    np.testing.assert_allclose(turned, direct, atol=1e-9)


CFG = build_config(
    {
        "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
        "perturbation": {"n_trials": 6},
        "icp": {"max_iterations": 20},
        "generation": {"icp_threads": 1},
        "model": {"size": "tiny", "covariance_from": "bottleneck", "scan_voxel_m": 0.8,
                  "map_features": True},
        "train": {"epochs": 2, "batch_size": 4, "samples_per_epoch": 8, "lr": 3e-3,
                  "patience": 2, "n_plot_scans": 0, "augment": True},
    }
)  # fmt: skip

SPLITS = {**dict.fromkeys(range(4, 12), "train"), 12: "val", 13: "val", 14: "test", 15: "test"}


@pytest.fixture(scope="module")
def generated(sim_root, tmp_path_factory):
    """Covariance and trials tables of 12 simulated frames, as `neucov generate` writes them."""
    from neucov.store import CovarianceStore

    root = tmp_path_factory.mktemp("tables")
    roots = {name: str(root / name) for name in generate.TABLES}
    reader = KittiOdometryReader(sim_root, "00")
    frames = tuple(SPLITS)
    generate.process_shard(
        reader, generate.Shard("00", frames, tuple(SPLITS[f] for f in frames)), CFG, roots
    )
    return CovarianceStore(roots), reader


def test_training_features_come_from_the_first_trials_icp_result(generated, sim_root):
    from neucov.learning.fit import load_data
    from neucov.sql import connect

    store, reader = generated
    data = load_data(store, lambda s: KittiOdometryReader(sim_root, s), CFG)
    train = data["train"]
    assert len(train) == 8 and data.skipped["train"].total == 0
    con = connect({"trials": store.uri("trials")})
    xi = dict(con.sql("SELECT frame, xi_err FROM trials WHERE trial = 0").fetchall())
    builder = ProblemBuilder(reader, CFG.local_map, CFG.seed)
    for i in (0, 5):
        frame = train.targets[i].frame
        points, refl = train.scan(i)
        lmap = builder.build(frame, 0).local_map
        T_icp = se3_exp(np.asarray(xi[frame]))
        radius = CFG.icp.max_correspondence_m
        expected = brute_force(points.astype(np.float64), lmap.points, lmap.normals, T_icp,
                               radius, 2 * radius)  # fmt: skip
        assert refl.shape == (len(points), 7)
        np.testing.assert_allclose(refl[:, 1:], expected, atol=1e-6)
        at_gt = brute_force(points.astype(np.float64), lmap.points, lmap.normals, np.eye(4),
                            radius, 2 * radius)  # fmt: skip
        assert not np.allclose(refl[:, 1:], at_gt, atol=1e-6)


@pytest.fixture(scope="module")
def trained(generated, sim_root, tmp_path_factory):
    from neucov.learning.fit import load_data, train_model

    store, _ = generated
    data = load_data(store, lambda s: KittiOdometryReader(sim_root, s), CFG)
    return data, train_model(data, CFG, tmp_path_factory.mktemp("ckpt"), resume=False)


def test_a_tiny_map_aware_model_trains_and_predicts_spd_covariances(generated, trained):
    from neucov.learning.inference import predict_covariances

    _, reader = generated
    data, trained = trained
    assert trained.model.map_features
    assert np.all(np.isfinite(trained.Y_test)) and np.all(np.linalg.eigvalsh(trained.Y_test) > 0)
    # The inference path (the filter's): raw scan, prior map and ICP result -> the same input.
    frame = data["test"].targets[0].frame
    lmap = ProblemBuilder(reader, CFG.local_map, CFG.seed).build(frame, 0).local_map
    scan = reader.scan(frame)
    T_icp = data["test"].map_store.T_icp[("00", frame)]
    prepared = trained.preparer.with_map(
        scan.points_velo, scan.reflectance, PriorMap(lmap.points, lmap.normals), T_icp,
        CFG.icp.max_correspondence_m,
    )  # fmt: skip
    Y = predict_covariances(trained.model, [prepared])
    np.testing.assert_allclose(Y[0], trained.Y_test[0], rtol=1e-5, atol=1e-12)
    # A scan-only input is refused by a map-aware network, not silently accepted.
    with pytest.raises(ValueError, match="map feature channels"):
        predict_covariances(trained.model, [trained.preparer(scan.points_velo, scan.reflectance)])


def test_the_filter_predicts_against_its_prior_map_at_the_icp_result(generated, trained, tmp_path):
    from neucov.evaluation.localizer import MapLocalizer
    from neucov.evaluation.strategies import at_icp_result, build_strategies
    from neucov.icp.factory import make_engine
    from neucov.learning.checkpoint import save_weights
    from neucov.learning.predictor import ScanCovarianceModel, SequencePredictor, WeightsModel

    _, reader = generated
    _, trained = trained
    weights = WeightsModel(save_weights(trained.model, trained.preparer, tmp_path / "w.pt"))
    seen = []

    def predict(scans, closed_forms=None, maps=None):
        seen.append(maps)
        return weights.predict(scans, closed_forms, maps)

    model = ScanCovarianceModel("weights.pt", None, predict, None, map_features=True)
    predictor = SequencePredictor(model, lambda s: reader)
    localizer = MapLocalizer(reader, make_engine(CFG.icp, 1), CFG.local_map, CFG.seed, 1.0)
    frame = 20
    T_gt = reader.pose(frame)
    T_pred = T_gt @ se3_exp(np.array([0.06, -0.04, 0.02, 0.0, 0.0, 0.01]))
    measurement = localizer.measure(frame, T_pred)
    (strategy,) = build_strategies(["predicted"], "00", [frame], None, predictor)
    assert strategy.map_aware and strategy.covariances is None
    Y = at_icp_result(strategy, localizer.closed_form, "00", measurement, localizer.map_input)
    assert np.all(np.isfinite(Y)) and np.all(np.linalg.eigvalsh(Y) > 0)
    (m,) = seen[0]
    T_local = np.linalg.inv(T_gt) @ measurement.T_world_velo
    np.testing.assert_allclose(m.T_map_scan, T_local, atol=1e-12)
    assert not np.allclose(m.T_map_scan, np.eye(4), atol=1e-4)
    lmap = ProblemBuilder(reader, CFG.local_map, CFG.seed).build(frame, 0).local_map
    np.testing.assert_array_equal(m.prior.points, lmap.points)
    # Scan-only prediction of a map-aware model is refused, naming why.
    with pytest.raises(DataError, match="map-aware"):
        predictor.predict("00", [frame])


def test_map_features_is_in_the_training_key_and_the_variant():
    from neucov.learning.fit import training_key, variant_name

    scan_only = CFG.model_copy(
        update={"model": CFG.model.model_copy(update={"map_features": False})}
    )
    assert training_key(scan_only) != training_key(CFG)
    assert variant_name(CFG) == "cylinder3d-map" and variant_name(scan_only) == "cylinder3d"
