"""Cholesky head parameterisation and the covariance loss, against torch.distributions and
closed forms, in float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal, kl_divergence

from neucov.errors import DataError
from neucov.learning.loss import (
    RESOLUTION_VAR,
    covariance_loss,
    covariance_metrics,
    gaussian_kl,
    gaussian_kl_cholesky,
    huber_upper,
    mae_axis,
    mae_upper,
    regularised_cholesky,
)
from neucov.models.head import (
    CovarianceHead,
    cholesky_to_raw,
    covariance_from_cholesky,
    fit_axis_scale,
    raw_to_cholesky,
)


def random_spd(batch: int, seed: int, log_std=(-3.0, 0.0)) -> torch.Tensor:
    """Y = D R D: a random correlation R (condition ~10-100), per-axis std 10^U(log_std)."""
    gen = torch.Generator().manual_seed(seed)
    A = torch.randn(batch, 6, 12, generator=gen, dtype=torch.float64)
    C = A @ A.mT / 12
    d = torch.diagonal(C, dim1=-2, dim2=-1).sqrt()
    R = C / d[:, :, None] / d[:, None, :]
    std = 10 ** (
        torch.rand(batch, 6, generator=gen, dtype=torch.float64) * (log_std[1] - log_std[0])
        + log_std[0]
    )
    return std[:, :, None] * R * std[:, None, :]


def test_kl_matches_torch_distributions():
    Y_p, Y_q = random_spd(16, 0), random_spd(16, 1)
    zero = torch.zeros(16, 6, dtype=torch.float64)
    expected = kl_divergence(MultivariateNormal(zero, Y_p), MultivariateNormal(zero, Y_q))
    # the relative jitter 1e-12 moves the KL of these (variances 1e-6 .. 1) by < 1e-6 relative
    bare = gaussian_kl(Y_p, Y_q, resolution_var=None)
    torch.testing.assert_close(bare, expected, rtol=1e-6, atol=1e-9)
    # by default both sides get the resolution floor: the KL of the floored Gaussians
    F = torch.diag(torch.tensor(RESOLUTION_VAR, dtype=torch.float64))
    floored = kl_divergence(MultivariateNormal(zero, Y_p + F), MultivariateNormal(zero, Y_q + F))
    torch.testing.assert_close(gaussian_kl(Y_p, Y_q), floored, rtol=1e-6, atol=1e-9)
    assert bool((floored < expected).all())  # the floor hides differences below the resolution
    L_p = torch.linalg.cholesky(Y_p)
    torch.testing.assert_close(
        gaussian_kl_cholesky(L_p, torch.linalg.cholesky(Y_q)), expected, rtol=1e-9, atol=1e-9
    )
    torch.testing.assert_close(
        gaussian_kl(Y_p, Y_p), torch.zeros(16, dtype=torch.float64), rtol=0, atol=1e-9
    )


def test_kl_is_finite_for_near_singular_ground_truth():
    gen = torch.Generator().manual_seed(2)
    Q, _ = torch.linalg.qr(torch.randn(6, 6, generator=gen, dtype=torch.float64))
    near = Q @ torch.diag(torch.logspace(-14, -1, 6, dtype=torch.float64)) @ Q.T
    singular = (
        Q @ torch.diag(torch.tensor([0.0, 1e-3, 1e-3, 1e-2, 1e-2, 1e-1], dtype=torch.float64)) @ Q.T
    )
    Y_gt = torch.stack((near, singular, torch.zeros(6, 6, dtype=torch.float64)))
    L_hat = torch.linalg.cholesky(random_spd(3, 3)).requires_grad_()
    loss = covariance_loss(L_hat, Y_gt)
    assert torch.isfinite(loss.total) and loss.kl > 0
    loss.total.backward()
    assert torch.isfinite(L_hat.grad).all()
    # the jitter is negligible where the matrix is well conditioned; the floor is added exactly
    Y = random_spd(4, 4)
    torch.testing.assert_close(
        regularised_cholesky(Y, resolution_var=None), torch.linalg.cholesky(Y), rtol=1e-6, atol=0
    )
    F = torch.diag(torch.tensor(RESOLUTION_VAR, dtype=torch.float64))
    torch.testing.assert_close(
        regularised_cholesky(Y), torch.linalg.cholesky(Y + F), rtol=1e-6, atol=0
    )
    # a rank-deficient target: a prediction below the resolution costs nothing, since both
    # sides are floored alike
    below = covariance_loss(
        1e-9 * torch.eye(6, dtype=torch.float64).expand(1, 6, 6),
        torch.zeros(1, 6, 6, dtype=torch.float64),
    )
    assert float(below.kl) < 1e-6
    with pytest.raises(DataError, match="not positive definite"):
        regularised_cholesky(-torch.eye(6, dtype=torch.float64)[None])


def test_loss_and_metrics_share_one_regularisation():
    """The KL the loss minimises is the KL the metrics report, for near-singular targets too,
    and both equal torch.distributions' KL of the floored Gaussians."""
    gen = torch.Generator().manual_seed(9)
    Q, _ = torch.linalg.qr(torch.randn(6, 6, generator=gen, dtype=torch.float64))
    singular = Q @ torch.diag(torch.tensor([0, 1e-20, 1e-8, 1e-6, 1e-4, 1e-2])).double() @ Q.T
    Y_gt = torch.cat([random_spd(5, 10), singular[None]])
    L_hat = torch.linalg.cholesky(random_spd(6, 11, log_std=(-5.0, -1.0)))
    loss = covariance_loss(L_hat, Y_gt)
    metrics = covariance_metrics(L_hat @ L_hat.mT, Y_gt)
    assert float(loss.kl) == pytest.approx(metrics.kl, rel=1e-12)
    F = torch.diag(torch.tensor(RESOLUTION_VAR, dtype=torch.float64))
    zero = torch.zeros(6, 6, dtype=torch.float64)[:, 0]
    expected = kl_divergence(
        MultivariateNormal(zero, L_hat @ L_hat.mT + F), MultivariateNormal(zero, Y_gt + F)
    ).mean()
    assert float(loss.kl) == pytest.approx(float(expected), rel=1e-6)


def test_huber_and_loss_weights_against_elementwise_formula():
    Y_gt = random_spd(5, 5, log_std=(-1.0, 0.5))
    L_hat = torch.linalg.cholesky(random_spd(5, 6, log_std=(-1.0, 0.5)))
    Y_hat = L_hat @ L_hat.mT
    delta = 0.3
    expected = torch.zeros(5, dtype=torch.float64)
    for b in range(5):
        for i in range(6):
            for j in range(i, 6):
                x = abs(float(Y_hat[b, i, j] - Y_gt[b, i, j]))
                expected[b] += 0.5 * x * x if x <= delta else delta * (x - 0.5 * delta)
    torch.testing.assert_close(huber_upper(Y_hat, Y_gt, delta), expected)
    loss = covariance_loss(L_hat, Y_gt, delta=delta)
    torch.testing.assert_close(loss.huber, expected.mean())
    torch.testing.assert_close(loss.total, 0.1 * loss.kl + 0.9 * loss.huber)
    exact = covariance_loss(torch.linalg.cholesky(Y_gt), Y_gt)
    assert float(exact.total) < 1e-9


def test_metrics_against_direct_sums():
    Y_hat, Y_gt = random_spd(7, 7), random_spd(7, 8)
    diff = (Y_hat - Y_gt).abs()
    upper = [diff[:, i, j] for i in range(6) for j in range(i, 6)]
    torch.testing.assert_close(mae_upper(Y_hat, Y_gt), torch.stack(upper).mean())
    torch.testing.assert_close(mae_axis(Y_hat, Y_gt, "yaw"), diff[:, 5, 5].mean())
    m = covariance_metrics(Y_hat, Y_gt)
    assert m.mae_x == pytest.approx(float(diff[:, 0, 0].mean()))
    assert m.mae_y == pytest.approx(float(diff[:, 1, 1].mean()))
    assert m.kl == pytest.approx(float(gaussian_kl(Y_hat, Y_gt).mean()))


def test_parameterisation_round_trip_and_structure():
    Y = random_spd(6, 9, log_std=(-5.0, -0.5))
    s = fit_axis_scale(Y)
    L = torch.linalg.cholesky(Y)
    raw = cholesky_to_raw(L, s, diag_floor=0.0)
    torch.testing.assert_close(raw_to_cholesky(raw, s, diag_floor=0.0), L, rtol=1e-9, atol=0)
    L2 = raw_to_cholesky(torch.randn(50, 21, dtype=torch.float64) * 10, s)
    assert torch.equal(L2, torch.tril(L2)) and bool((torch.diagonal(L2, dim1=1, dim2=2) > 0).all())


def test_fit_axis_scale_is_geometric_mean_of_std():
    variances = torch.tensor(
        [[1e-8, 1e-2, 4.0, 1.0, 1.0, 1.0], [1e-6, 1e-4, 1.0, 1.0, 1.0, 1.0]], dtype=torch.float64
    )
    s = fit_axis_scale(torch.diag_embed(variances))
    torch.testing.assert_close(
        s, torch.tensor([10**-3.5, 10**-1.5, 2**0.5, 1.0, 1.0, 1.0], dtype=torch.float64)
    )
    with pytest.raises(DataError):
        fit_axis_scale(torch.zeros(2, 6, 6))


def test_head_starts_at_training_scale():
    s = torch.tensor([0.1, 0.1, 0.01, 1e-3, 1e-3, 3e-3])
    head = CovarianceHead(8, (16,), axis_scale=s)
    Y = covariance_from_cholesky(head(torch.randn(4, 8)))
    ratio = torch.diagonal(Y, dim1=1, dim2=2) / s.double() ** 2
    assert bool(((ratio > 0.8) & (ratio < 1.25)).all())


def test_raw_outputs_reach_covariances_spanning_ten_decades():
    """Adam on the 21 raw outputs alone fits targets with eigenvalues 1e-10 .. 1e-1."""
    Y_gt = random_spd(8, 10, log_std=(-5.0, -0.5))
    eig = torch.linalg.eigvalsh(Y_gt)
    assert eig.min() < 1e-9 and eig.max() > 1e-2
    s = fit_axis_scale(Y_gt)
    raw = cholesky_to_raw(torch.eye(6, dtype=torch.float64).expand(8, 6, 6), torch.ones(6))
    raw = raw.clone().requires_grad_()
    L_gt = regularised_cholesky(Y_gt)
    steps = 2000
    # a short second-moment memory: the first steps' gradients are orders of magnitude larger
    opt = torch.optim.Adam([raw], lr=0.05, betas=(0.9, 0.9))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, 0.01 ** (1 / steps))
    for _ in range(steps):
        kl = gaussian_kl_cholesky(raw_to_cholesky(raw, s), L_gt)
        opt.zero_grad()
        kl.sum().backward()
        opt.step()
        sched.step()
    assert float(kl.detach().max()) < 1e-4


def test_the_target_to_prediction_kl_is_torch_distributions_kl_with_the_arguments_swapped():
    from neucov.learning.loss import directed_kl

    rng = np.random.default_rng(3)
    floor = torch.diag(torch.tensor(RESOLUTION_VAR, dtype=torch.float64))
    for _ in range(3):
        A, B = rng.normal(size=(2, 6, 6)) * 1e-2
        P, Q = torch.as_tensor(A @ A.T), torch.as_tensor(B @ B.T)
        expected = kl_divergence(
            MultivariateNormal(torch.zeros(6, dtype=torch.float64), Q + floor),
            MultivariateNormal(torch.zeros(6, dtype=torch.float64), P + floor),
        )
        got = directed_kl(P, Q, "target_to_prediction")
        assert float(got) == pytest.approx(float(expected), rel=1e-5)


def test_on_single_draw_targets_only_the_target_to_prediction_kl_is_minimised_by_the_truth():
    """Targets b b^T with b ~ N(0, S): the expected KL(target || c S) is least at c = 1 (a
    proper score), while the paper's direction keeps falling as the prediction shrinks."""
    from neucov.learning.loss import directed_kl

    rng = np.random.default_rng(4)
    S = np.diag([1e-4, 4e-5, 2e-5, 1e-7, 1e-7, 4e-7])
    b = rng.multivariate_normal(np.zeros(6), S, size=4000)
    Y = torch.as_tensor(b[:, :, None] * b[:, None, :])
    scales = [0.25, 0.5, 1.0, 2.0, 4.0]

    def mean_kl(c, direction):
        P = torch.as_tensor(c * S).expand_as(Y)
        return float(directed_kl(P, Y, direction).mean())

    proper = [mean_kl(c, "target_to_prediction") for c in scales]
    paper = [mean_kl(c, "prediction_to_target") for c in scales]
    assert int(np.argmin(proper)) == scales.index(1.0), proper
    assert paper == sorted(paper), paper
