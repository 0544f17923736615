"""Perturbations: per-trial reproducibility, the requested distribution, left-multiplied poses."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from neucov.generation.perturb import initial_poses, sample_perturbations
from neucov.lie import se3_exp

SIGMA_M = np.array([1.0, 0.5, 0.2])
SIGMA_DEG = np.array([5.0, 2.0, 1.0])


def test_a_trial_alone_equals_the_same_trial_in_its_batch():
    batch = sample_perturbations(7, "00", 42, 50, SIGMA_M, SIGMA_DEG)
    for trial in (0, 17, 49):
        alone = sample_perturbations(7, "00", 42, 1, SIGMA_M, SIGMA_DEG, first_trial=trial)
        np.testing.assert_array_equal(alone[0], batch[trial])
    shards = [
        sample_perturbations(7, "00", 42, 10, SIGMA_M, SIGMA_DEG, first_trial=s)
        for s in range(0, 50, 10)
    ]
    np.testing.assert_array_equal(np.concatenate(shards), batch)


@pytest.mark.parametrize(
    "other", [(8, "00", 42), (7, "01", 42), (7, "00", 43), (7, "0", 42), (7, "000", 42)]
)
def test_seed_sequence_and_frame_all_change_the_draw(other):
    a = sample_perturbations(7, "00", 42, 5, SIGMA_M, SIGMA_DEG)
    b = sample_perturbations(*other, 5, SIGMA_M, SIGMA_DEG)
    assert not np.any(np.isclose(a, b))


def test_draws_are_identical_in_a_fresh_process_with_another_hash_seed():
    code = (
        "import numpy as np; from neucov.generation.perturb import sample_perturbations as s;"
        "print(' '.join(v.hex() for v in s(3, 'sim_street', 9, 4, [1, 1, 1], [5, 5, 5]).ravel()))"
    )
    env = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, check=True, text=True
    )
    there = np.array([float.fromhex(v) for v in out.stdout.split()]).reshape(4, 6)
    here = sample_perturbations(3, "sim_street", 9, 4, [1, 1, 1], [5, 5, 5])
    np.testing.assert_array_equal(there, here)


def test_distribution_has_the_requested_sigmas_and_no_correlation():
    n = 20_000
    xi = sample_perturbations(1, "05", 100, n, SIGMA_M, SIGMA_DEG)
    sigma = np.concatenate([SIGMA_M, np.deg2rad(SIGMA_DEG)])
    z = xi / sigma
    # n = 20,000 standard normals: sd of the mean 0.007, of the sd 0.005, of a correlation 0.007.
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=0.035)
    np.testing.assert_allclose(z.std(axis=0, ddof=1), 1.0, atol=0.025)
    corr = np.corrcoef(z, rowvar=False)
    np.testing.assert_allclose(corr, np.eye(6), atol=0.035)


def test_initial_poses_left_multiply_the_ground_truth():
    xi = sample_perturbations(2, "00", 5, 8, SIGMA_M, SIGMA_DEG)
    T_gt = se3_exp(np.array([3.0, -1.0, 0.5, 0.1, -0.2, 0.3]))
    T = initial_poses(xi, T_gt)
    assert T.shape == (8, 4, 4)
    for i in range(8):
        # Rotation part checked against scipy's rotation vector, independent of neucov.lie.
        R_expected = Rotation.from_rotvec(xi[i, 3:]).as_matrix() @ T_gt[:3, :3]
        np.testing.assert_allclose(T[i, :3, :3], R_expected, atol=1e-12)
        np.testing.assert_allclose(T[i], se3_exp(xi[i]) @ T_gt, atol=1e-12)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(3,\)"):
        sample_perturbations(0, "00", 0, 3, [1.0, 1.0], SIGMA_DEG)
    with pytest.raises(ValueError, match="non-negative"):
        sample_perturbations(-1, "00", 0, 3, SIGMA_M, SIGMA_DEG)
    with pytest.raises(ValueError, match=r"\(n, 6\)"):
        initial_poses(np.zeros((3, 5)), np.eye(4))
