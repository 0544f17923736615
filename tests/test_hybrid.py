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


def _blend_reference(C, M, scale, weight, axis):
    """S expm((1 - w) logm(S^-1 c C S^-1) + w logm(S^-1 M S^-1)) S with scipy's logm and expm."""
    S = np.outer(axis, axis)
    log_b = (1 - weight) * scipy.linalg.logm(scale * C / S).real
    log_b += weight * scipy.linalg.logm(M / S).real
    return scipy.linalg.expm(log_b) * S


def test_the_mean_blend_is_the_log_euclidean_interpolation_scipy_computes():
    from neucov.models.head import scaled_log

    rng = np.random.default_rng(7)
    C = np.stack([_spd(rng, SCALE) for _ in range(3)])
    M = _spd(rng, SCALE * 3)
    axis = torch.as_tensor(SCALE)
    log_mean = scaled_log(torch.as_tensor(M), axis)
    for weight in (0.0, 0.3, 1.0):
        _, factor = closed_form_features(torch.as_tensor(C), axis, np.log(20.0), weight, log_mean)
        for b in range(3):
            got = (factor[b] @ factor[b].mT).numpy()
            np.testing.assert_allclose(
                got, _blend_reference(C[b], M, 20.0, weight, SCALE), rtol=1e-8, atol=1e-20
            )
    # w = 1 is the mean covariance whatever the closed form.
    np.testing.assert_allclose((factor @ factor.mT).numpy(), np.broadcast_to(M, C.shape), rtol=1e-8)


def test_an_untrained_blended_hybrid_predicts_the_blend_and_old_models_the_closed_form():
    rng = np.random.default_rng(8)
    C = torch.as_tensor(np.stack([_spd(rng, SCALE) for _ in range(4)]))
    M = _spd(rng, SCALE * 2)
    features = torch.randn(4, 8)
    head = ClosedFormCorrectionHead(8, (16,), axis_scale=torch.as_tensor(SCALE))
    head.set_mean_blend(12.0, 0.4, torch.as_tensor(M))
    with torch.no_grad():
        head.out.weight.zero_()
    L = head(features, C).double()
    for b in range(4):
        np.testing.assert_allclose(
            (L[b] @ L[b].mT).detach().numpy(),
            _blend_reference(C[b].numpy(), M, 12.0, 0.4, SCALE),
            rtol=2e-5,
        )
    # A model saved before the blend existed has no prior buffers: it loads and keeps predicting
    # scale x C through its correction's bias, as it did.
    old = ClosedFormCorrectionHead(8, (16,), axis_scale=torch.as_tensor(SCALE))
    old.set_correction_scale(7.0)
    with torch.no_grad():
        old.out.weight.zero_()
    state = {k: v for k, v in old.state_dict().items() if not k.startswith("prior_")}
    assert len(state) == len(old.state_dict()) - 4
    fresh = ClosedFormCorrectionHead(8, (16,))
    fresh.set_mean_blend(3.0, 0.9, torch.as_tensor(M))  # overwritten by the load
    fresh.load_state_dict(state)
    L = fresh(features, C).double()
    np.testing.assert_allclose((L @ L.mT).detach().numpy(), 7.0 * C.numpy(), rtol=2e-5)


def test_the_blend_weight_follows_what_the_closed_form_tells():
    from neucov.learning.loss import fit_mean_blend

    rng = np.random.default_rng(9)
    axis = torch.as_tensor(SCALE)
    n = 3000
    C = np.stack([_spd(rng, SCALE * 10 ** rng.uniform(-1, 1)) for _ in range(n)])
    # Errors drawn from each scan's own closed form: the blend keeps the closed form.
    b = np.stack([rng.multivariate_normal(np.zeros(6), c) for c in C])
    Y = torch.as_tensor(b[:, :, None] * b[:, None, :])
    weight, _ = fit_mean_blend(Y, torch.as_tensor(C), 1.0, axis, "target_to_prediction")
    assert weight <= 0.1
    # Errors from one covariance the closed forms know nothing of: the blend is the mean.
    M = _spd(rng, SCALE)
    b = rng.multivariate_normal(np.zeros(6), M, size=n)
    Y = torch.as_tensor(b[:, :, None] * b[:, None, :])
    weight, mean = fit_mean_blend(Y, torch.as_tensor(C), 1.0, axis, "target_to_prediction")
    assert weight >= 0.9
    np.testing.assert_allclose(mean.numpy(), Y.mean(0).numpy())


def test_the_summed_base_is_c_times_the_closed_form_plus_w_times_the_mean_and_fits_them():
    """mean_sum: an untrained hybrid predicts c C + w M exactly; fitted on errors drawn from
    that sum, fit_mean_sum finds c and w again (the negative log-likelihood's minimum)."""
    from neucov.learning.loss import fit_mean_sum

    rng = np.random.default_rng(10)
    axis = torch.as_tensor(SCALE)
    d = rng.normal(size=(4, 6)) * SCALE  # low-rank closed forms, as the shifted grids' d d^T
    C = torch.as_tensor(d[:, :, None] * d[:, None, :])
    M = _spd(rng, SCALE)
    head = ClosedFormCorrectionHead(8, (16,), axis_scale=axis)
    head.set_mean_sum(2.5, 0.3, torch.as_tensor(M))
    with torch.no_grad():
        head.out.weight.zero_()
    L = head(torch.randn(4, 8), C).double()
    np.testing.assert_allclose(
        (L @ L.mT).detach().numpy(), 2.5 * C.numpy() + 0.3 * M, rtol=1e-6, atol=1e-14
    )
    # The mean the sum adds is the targets' mean (4 E[C] + 0.5 M here): the scale on each scan's
    # own C is what the fit identifies.
    n = 800
    d = rng.normal(size=(n, 6)) * SCALE * 10 ** rng.uniform(-0.5, 0.5, (n, 1))
    C = d[:, :, None] * d[:, None, :]
    b = np.stack([rng.multivariate_normal(np.zeros(6), 4.0 * c + 0.5 * M) for c in C])
    Y = torch.as_tensor(b[:, :, None] * b[:, None, :])
    c, w, mean = fit_mean_sum(Y, torch.as_tensor(C), axis, "target_to_prediction")
    assert c == pytest.approx(4.0, rel=0.35) and 0.1 < w < 1.0
    np.testing.assert_allclose(mean.numpy(), Y.mean(0).numpy())
    # Errors that ignore the closed form: the sum keeps almost nothing of it.
    b = rng.multivariate_normal(np.zeros(6), M, size=n)
    Y = torch.as_tensor(b[:, :, None] * b[:, None, :])
    c_none, w_none, _ = fit_mean_sum(Y, torch.as_tensor(C), axis, "target_to_prediction")
    assert c_none < 0.1 and w_none > 0.8
