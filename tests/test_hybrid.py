"""The hybrid covariance model: a learned correction of the closed form at the ICP result.

Against independent references: scipy's matrix logarithm for the head's features, the closed
form recomputed from the trials table's own ICP result for the generated column, the adjoint for
the augmentation.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.errors import DataError
from neucov.generation import ProblemBuilder
from neucov.generation import job as generate
from neucov.generation.closed_forms import censi_covariance, hessian_covariance
from neucov.icp.factory import make_engine
from neucov.learning.trainset import augment
from neucov.lie import se3_exp
from neucov.models import ClosedFormCorrectionHead, CovarianceHead, closed_form_features
from neucov.models.head import LOG_FEATURE_SCALE


def _spd(rng, scale):
    A = rng.normal(size=(6, 6))
    return (A @ A.T + 0.1 * np.eye(6)) * np.outer(scale, scale)


SCALE = np.array([0.02, 0.02, 0.01, 1e-3, 1e-3, 2e-3])


def test_features_are_the_matrix_log_of_the_scaled_closed_form():
    rng = np.random.default_rng(0)
    C = np.stack([_spd(rng, SCALE) for _ in range(3)])
    features, factor = closed_form_features(torch.as_tensor(C), torch.as_tensor(SCALE))
    rows, cols = np.tril_indices(6)
    for b in range(3):
        log_C = scipy.linalg.logm(C[b] / np.outer(SCALE, SCALE)).real
        weight = np.where(rows == cols, 1.0, np.sqrt(2.0))
        np.testing.assert_allclose(
            features[b].numpy() * LOG_FEATURE_SCALE, log_C[rows, cols] * weight, atol=1e-8
        )
        # The feature norm is the matrix log's Frobenius norm: rotation-invariant information.
        assert np.linalg.norm(features[b].numpy()) * LOG_FEATURE_SCALE == pytest.approx(
            np.linalg.norm(log_C), rel=1e-6
        )
        F = factor[b].numpy()
        np.testing.assert_allclose(F @ F.T, C[b], rtol=1e-9, atol=1e-18)
        assert np.allclose(np.triu(F, 1), 0)


def test_an_untrained_hybrid_predicts_the_closed_form_and_learns_a_correction():
    rng = np.random.default_rng(1)
    C = torch.as_tensor(np.stack([_spd(rng, SCALE) for _ in range(4)]))
    head = ClosedFormCorrectionHead(8, (16,), axis_scale=torch.as_tensor(SCALE))
    with torch.no_grad():
        head.out.weight.zero_()
    features = torch.randn(4, 8)
    L = head(features, C)
    assert torch.allclose(torch.triu(L, 1), torch.zeros_like(L))
    Y_hat = (L.double() @ L.double().mT).detach().numpy()
    np.testing.assert_allclose(Y_hat, C.numpy(), rtol=2e-5, atol=1e-12)
    # Gradients reach the correction, so training can move it away from the closed form.
    (L**2).sum().backward()
    assert head.out.bias.grad is not None and torch.isfinite(head.out.bias.grad).all()
    with pytest.raises(DataError, match="hybrid"):
        head(features)
    with pytest.raises(DataError, match="scan-only"):
        CovarianceHead(8, (16,))(features, C)


def test_augmentation_moves_the_closed_form_with_the_scan():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(50, 3))
    Y, C = _spd(rng, SCALE), _spd(rng, SCALE)
    T = se3_exp(np.array([1.0, -2.0, 0.0, 0.0, 0.0, 0.4]))
    p1, Y1, C1 = augment(pts, Y, T, C)
    p2, C2 = augment(pts, C, T)
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_allclose(C1, C2)
    np.testing.assert_allclose(Y1, augment(pts, Y, T)[1])


def test_generated_closed_forms_at_the_icp_result_come_from_the_first_trials_result(sim_root):
    cfg = build_config(
        {
            "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
            "perturbation": {"n_trials": 6},
            "icp": {"max_iterations": 30},
            "generation": {"icp_threads": 1},
        }
    )
    reader = KittiOdometryReader(sim_root, "00")
    builder = ProblemBuilder(reader, cfg.local_map, cfg.seed)
    engine = make_engine(cfg.icp, cfg.generation.icp_threads)
    frame = [f for f in reader.frames if reader.has_scan(f)][10]
    row, trials = generate.process_frame(frame, builder, cfg, engine)
    problem = builder.build(frame).problem
    radius = cfg.icp.max_correspondence_m
    T_icp = se3_exp(np.asarray(trials[0]["xi_err"]))
    assert np.linalg.norm(trials[0]["xi_err"]) > 0
    for column, closed_form in (("hessian", hessian_covariance), ("censi", censi_covariance)):
        np.testing.assert_allclose(
            row[f"cov_{column}_icp"], closed_form(problem, T_icp, radius).cov, rtol=1e-9
        )
        np.testing.assert_allclose(
            row[f"cov_{column}"], closed_form(problem, np.eye(4), radius).cov, rtol=1e-9
        )
        assert not np.array_equal(row[f"cov_{column}_icp"], row[f"cov_{column}"])


def test_the_closed_form_scale_fitted_on_single_draws_recovers_the_true_scale():
    from neucov.learning.loss import fit_closed_form_scale

    rng = np.random.default_rng(5)
    S = np.diag([1e-4, 4e-5, 2e-5, 1e-7, 1e-7, 4e-7])
    b = rng.multivariate_normal(np.zeros(6), S, size=4000)
    Y = torch.as_tensor(b[:, :, None] * b[:, None, :])
    C = torch.as_tensor(S / 7.0).expand_as(Y)
    assert fit_closed_form_scale(Y, C, "target_to_prediction") == pytest.approx(7.0, rel=0.1)
    head = ClosedFormCorrectionHead(8, (16,), axis_scale=torch.as_tensor(SCALE))
    head.set_correction_scale(7.0)
    with torch.no_grad():
        head.out.weight.zero_()
    L = head(torch.randn(2, 8), C[:2]).double()
    np.testing.assert_allclose((L @ L.mT).detach().numpy(), 7.0 * C[:2].numpy(), rtol=2e-5)
