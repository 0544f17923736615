"""The validation calibration: one scale that makes the mean NEES exactly 6 (checked against an
independent NEES), and the weights file that carries it and the model as initialised to the
Kalman stage's "predicted" and "untrained" strategies."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from neucov.config import ModelConfig
from neucov.datasets import KittiOdometryReader
from neucov.errors import DataError
from neucov.learning.calibration import fit_calibration
from neucov.learning.checkpoint import save_weights
from neucov.learning.data import ScanPreparer
from neucov.learning.inference import predict_covariances
from neucov.learning.model import build_model
from neucov.learning.predictor import ScanCovarianceModel, SequencePredictor, WeightsModel

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _spd(rng, scale):
    A = rng.standard_normal((6, 6))
    return scale * (A @ A.T / 6 + 0.05 * np.eye(6))


def test_the_calibrated_mean_nees_is_six_to_numerical_precision():
    rng = np.random.default_rng(0)
    Y = np.stack([_spd(rng, 10 ** rng.uniform(-5, -3)) for _ in range(9)])
    # Errors about three times wider than predicted, 1-7 per scan, and one scan without any.
    errors = [rng.multivariate_normal(np.zeros(6), 3 * C, size=rng.integers(1, 8)) for C in Y]
    errors[4] = np.zeros((0, 6))
    cal = fit_calibration(Y, errors)

    # Independent NEES: the explicit inverse, each scan's mean, then the mean over scans.
    def mean_nees(s):
        pairs = [(C, E) for C, E in zip(Y, errors, strict=True) if len(E)]
        per_scan = [np.mean([e @ np.linalg.inv(s * C) @ e for e in E]) for C, E in pairs]
        return float(np.mean(per_scan))

    assert mean_nees(cal.scale) == pytest.approx(6.0, rel=1e-10)
    assert cal.mean_nees_before == pytest.approx(mean_nees(1.0), rel=1e-10)
    assert cal.scale > 1.5  # the model was overconfident
    assert (cal.n_scans, cal.n_errors) == (8, sum(len(e) for e in errors))
    with pytest.raises(DataError, match="no validation scan"):
        fit_calibration(Y[:2], [np.zeros((0, 6))] * 2)


def test_the_weights_file_carries_the_calibration_and_the_model_as_initialised(sim_root, tmp_path):
    cfg = ModelConfig(size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8)
    torch.manual_seed(0)
    start = build_model(cfg)
    start.head.set_axis_scale(torch.tensor([0.1, 0.1, 0.01, 0.001, 0.001, 0.01]))
    trained = build_model(cfg)
    trained.load_state_dict(start.state_dict())
    with torch.no_grad():  # "training": any other weights
        for p in trained.head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    trained.initial_state = start.state_dict()
    trained.calibration = {"trained": {"scale": 2.5}, "initial": {"scale": 0.75}}
    path = save_weights(trained, ScanPreparer(0.8), tmp_path / "weights.pt")
    _check_the_model_folder_carries_them_too(trained, start, sim_root, tmp_path / "folder")

    reader = KittiOdometryReader(sim_root, "00")
    raw = [(s.points_velo, s.reflectance) for s in (reader.scan(f) for f in (3, 9))]
    prep = ScanPreparer(0.8)
    weights = WeightsModel(path)
    initial = weights.initial()
    assert weights.calibration_scale == 2.5 and initial.calibration_scale == 0.75
    np.testing.assert_allclose(
        initial.predict(raw), predict_covariances(start, [prep(*r) for r in raw]), rtol=1e-6
    )
    np.testing.assert_allclose(
        weights.predict(raw), predict_covariances(trained, [prep(*r) for r in raw]), rtol=1e-6
    )
    assert not np.allclose(weights.predict(raw), initial.predict(raw))
    # The Kalman stage's predictor carries both to the strategies.
    untrained = ScanCovarianceModel("m (init)", None, initial.predict, None, 0.75)
    model = ScanCovarianceModel("m", None, weights.predict, None, 2.5, untrained)
    predictor = SequencePredictor(model, lambda seq: reader)
    assert predictor.calibration_scale == 2.5
    assert predictor.untrained.calibration_scale == 0.75
    np.testing.assert_allclose(predictor.untrained.predict("00", [3, 9]), initial.predict(raw))
    # A file without them: scale 1, no initial model.
    bare = build_model(cfg)
    assert WeightsModel(save_weights(bare, prep, tmp_path / "bare.pt")).initial() is None
    assert WeightsModel(tmp_path / "bare.pt").calibration_scale == 1.0


def _check_the_model_folder_carries_them_too(trained, start, sim_root, folder):
    """The logged model's plain files (model.json, weights.pt: what neucov loads without running
    any code) give the same calibrated and initial models as the self-describing weights file,
    and the folder alone builds both, even once it is gone."""
    import shutil

    from neucov.learning.model_files import write_model_files
    from neucov.learning.predictor import scan_model_from_folder

    write_model_files(trained, ScanPreparer(0.8), folder)
    reader = KittiOdometryReader(sim_root, "00")
    raw = [(s.points_velo, s.reflectance) for s in (reader.scan(f) for f in (3, 9))]
    model = scan_model_from_folder(folder, "m")
    shutil.rmtree(folder)
    prep = ScanPreparer(0.8)
    assert model.calibration_scale == 2.5 and model.untrained.calibration_scale == 0.75
    np.testing.assert_allclose(
        model.untrained.predict(raw), predict_covariances(start, [prep(*r) for r in raw]), rtol=1e-6
    )
    np.testing.assert_allclose(
        model.predict(raw), predict_covariances(trained, [prep(*r) for r in raw]), rtol=1e-6
    )


def test_a_model_whose_covariances_collapsed_is_left_uncalibrated_not_failed(monkeypatch):
    """A rank-deficient prediction (a model that learnt to predict nothing, as in the paper
    regime) cannot be calibrated: training keeps the model, at scale 1, with the reason."""
    from types import SimpleNamespace

    from neucov.learning import fit

    rng = np.random.default_rng(1)
    good = np.stack([_spd(rng, 1e-4) for _ in range(3)])
    collapsed = good.copy()
    collapsed[1] = np.outer(np.ones(6), np.ones(6)) * 1e-30  # rank 1: no Cholesky factor
    errors = [rng.standard_normal((2, 6)) * 1e-2 for _ in range(3)]

    class Data(SimpleNamespace):
        def __getitem__(self, name):
            return self.splits[name]

    data = Data(splits={"val": [0, 1, 2]}, val_icp_errors=errors)
    for Y, calibrated in ((good, True), (collapsed, False)):
        monkeypatch.setattr(fit, "evaluate_split", lambda *a, Y=Y: (None, None, Y))
        result = SimpleNamespace(model=None, initial_state=None)
        trained, _ = fit.calibrate(result, data, None, None)
        if calibrated:
            assert trained.scale == pytest.approx(fit_calibration(good, errors).scale, rel=1e-12)
        else:
            assert trained.scale == 1.0 and trained.source.startswith("not calibrated")
            with pytest.raises(DataError, match="not positive definite"):
                fit_calibration(collapsed, errors)
