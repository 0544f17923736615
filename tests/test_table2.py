"""Table 2's numbers: KL per scan floored and bare (against torch.distributions), the Monte
Carlo half-vs-half noise reference read from the trials table, the per-segment medians."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal, kl_divergence

from neucov import tables
from neucov.learning.loss import RESOLUTION_VAR
from neucov.learning.table2 import (
    half_covariances,
    kl_per_scan,
    segment_markdown,
    trial_halves,
)


def _spd(rng, scale):
    A = rng.standard_normal((6, 6))
    return scale * (A @ A.T / 6 + 0.05 * np.eye(6))


def _kl(P, Q):
    zero = torch.zeros(6, dtype=torch.float64)
    return float(kl_divergence(MultivariateNormal(zero, torch.as_tensor(P)),
                               MultivariateNormal(zero, torch.as_tensor(Q))))  # fmt: skip


def test_floored_and_bare_kl_against_torch_distributions():
    rng = np.random.default_rng(0)
    P = np.stack([_spd(rng, 1e-2) for _ in range(4)])
    Q = np.stack([_spd(rng, 1e-2) for _ in range(4)])
    F = np.diag(RESOLUTION_VAR)
    pairs = list(zip(P, Q, strict=True))
    np.testing.assert_allclose(kl_per_scan(P, Q), [_kl(p + F, q + F) for p, q in pairs], rtol=1e-6)
    bare = [_kl(p, q) for p, q in pairs]
    np.testing.assert_allclose(kl_per_scan(P, Q, floored=False), bare, rtol=1e-6)
    Q[1] = np.nan
    assert np.isnan(kl_per_scan(P, Q)[1]) and np.isfinite(kl_per_scan(P, Q)[0])


def test_noise_reference_halves_from_the_trials_table(tmp_path):
    rng = np.random.default_rng(1)
    S = np.diag([4e-4, 4e-4, 1e-4, 1e-6, 1e-6, 4e-6])
    xi = rng.multivariate_normal(np.zeros(6), S, size=200)
    rows = [
        {"frame": 7, "trial": i, "xi_init": np.zeros(6), "xi_err": xi[i], "fitness": 1.0,
         "inlier_rmse": 0.0, "iterations": 3, "engine": "fast", "config_hash": "h"}
        for i in range(len(xi))
    ]  # fmt: skip
    rng.shuffle(rows)  # the table's order is not the trial order
    tables.write(tmp_path, "trials", tables.to_table("trials", rows, "00"))
    A, B = trial_halves(tmp_path, [("00", 7), ("00", 8)], "h", "fast")
    even, odd = xi[0::2], xi[1::2]
    np.testing.assert_allclose(A[0], even.T @ even / 99, rtol=1e-12)
    np.testing.assert_allclose(B[0], odd.T @ odd / 99, rtol=1e-12)
    assert np.isnan(A[1]).all()  # no trials for frame 8
    a, b = half_covariances(xi)
    np.testing.assert_array_equal(a, A[0])
    # Two halves of one Gaussian agree far better than two different Gaussians: for two
    # independent estimates of n = 100 samples in d = 6 the KL is about d(d+1)/(2n) = 0.21.
    kl_same = kl_per_scan(a[None], b[None], floored=False)[0]
    assert 0.05 < kl_same < 1.5
    assert kl_per_scan(a[None], 10 * b[None], floored=False)[0] > 3 * kl_same


def test_with_map_draws_the_halves_are_the_even_and_the_odd_draws():
    # Trial i ran on draw i mod 5: the draws' errors are b_d = d (axis x), so each half's mean
    # shows which draws it holds.
    xi = np.zeros((50, 6))
    xi[:, 0] = np.arange(50) % 5
    a, b = half_covariances(xi, map_draws=5)
    np.testing.assert_allclose(a[0, 0], (10 * (0 + 4 + 16)) / 29)  # draws 0, 2, 4: 30 trials
    np.testing.assert_allclose(b[0, 0], (10 * (1 + 9)) / 19)  # draws 1, 3: 20 trials
    # One draw: even and odd trials, as before.
    a1, b1 = half_covariances(xi)
    np.testing.assert_allclose(a1[0, 0], (xi[0::2, 0] ** 2).sum() / 24)


def test_segment_breakdown_is_the_median_per_segment():
    kl = {"m": np.array([1.0, 3.0, 2.0, 10.0, np.nan])}
    text = segment_markdown(kl, ["street", "street", "street", "field", "field"])
    assert "| field (2) | street (3) |" in text
    assert "| m | 10 | 2 |" in text
    assert segment_markdown(kl, [None] * 5) == ""


@pytest.mark.parametrize("n", [3])
def test_half_covariances_need_four_trials(n):
    with pytest.raises(ValueError, match="n >= 4"):
        half_covariances(np.zeros((n, 6)))
