"""Random initial poses of the Monte Carlo trials: T_init = exp(xi) T_gt, xi ~ N(0, diag(sigma^2)).

Every trial draws from its own generator, seeded by the integers (seed, sequence, frame, trial),
so one trial can be re-run alone and gives the same start as inside its batch, and a shard of
trials [first_trial, first_trial + n) is the same whichever way the trials are split into jobs.
"""

from __future__ import annotations

import math
import zlib
from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from neucov.lie import se3_exp
from neucov.sections import _Section


class PerturbationConfig(_Section):
    """Initial-pose perturbation xi ~ N(0, diag(sigma^2)); order x, y, z, roll, pitch, yaw.

    ``regime`` names what the start distribution stands for (DESIGN.md, "Start-distribution
    regimes"): "paper" is the paper's recovery from a far start (1 m / 5 deg, wrong minima
    included), "deployment" is the filter's own one-step prediction error (a few centimetres,
    `neucov.generation.regime.measure_prediction_error` measures it). The name is hashed with
    the sigmas, so each regime has its own config hash, and stages refuse to mix regimes.

    A trial counts as a wrong minimum when its final error exceeds ``wrong_minimum_m`` in
    translation or ``wrong_minimum_deg`` in rotation (norms of the twist's halves); the
    covariances table stores the covariance of the other (converged) trials beside the paper's Y
    and the fraction of wrong minima as ``p_wrong_minimum``.
    """

    regime: Literal["paper", "deployment"] = "paper"
    n_trials: int = Field(1000, ge=2)
    sigma_m: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sigma_deg: tuple[float, float, float] = (5.0, 5.0, 5.0)
    wrong_minimum_m: float = Field(0.5, gt=0)
    wrong_minimum_deg: float = Field(2.0, gt=0)

    @field_validator("sigma_m", "sigma_deg")
    @classmethod
    def _non_negative(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(s) for s in v):
            raise ValueError(f"standard deviations must be finite, got {v}")
        if any(s < 0 for s in v):
            raise ValueError(f"standard deviations must be >= 0, got {v}")
        return v


def sequence_key(sequence: str) -> int:
    """A stable non-negative integer for a sequence name (CRC-32 of its UTF-8 bytes).

    CRC-32 rather than int(sequence): it accepts any name ("sim_street"), and "7" and "07" stay
    different sequences. Python's hash() is salted per process and would not be reproducible.
    """
    return zlib.crc32(sequence.encode("utf-8"))


def trial_seed(seed: int, sequence: str, frame: int, trial: int) -> np.random.SeedSequence:
    """The seed sequence of one trial; all four parts must be non-negative integers."""
    parts = (int(seed), sequence_key(sequence), int(frame), int(trial))
    if min(parts) < 0:
        raise ValueError(
            f"trial_seed: seed {seed}, frame {frame} and trial {trial} must be non-negative"
        )
    return np.random.SeedSequence(list(parts))


def sample_perturbations(
    seed: int,
    sequence: str,
    frame: int,
    n_trials: int,
    sigma_m: np.ndarray,
    sigma_deg: np.ndarray,
    first_trial: int = 0,
) -> np.ndarray:
    """Initial-pose perturbations of trials first_trial .. first_trial + n_trials - 1.

    Parameters
    ----------
    seed : configuration seed.
    sequence, frame : the reference scan.
    n_trials : number of trials to draw.
    sigma_m : (3,) standard deviations of x, y, z in metres.
    sigma_deg : (3,) standard deviations of roll, pitch, yaw in degrees; the rotation part is
        drawn as a rotation vector (axis-angle) omega ~ N(0, diag(sigma_rad^2)).
    first_trial : index of the first trial.

    Returns
    -------
    (n_trials, 6) xi = [x, y, z (m), omega_x, omega_y, omega_z (rad)].
    """
    sigma_m = np.asarray(sigma_m, dtype=np.float64).reshape(-1)
    sigma_deg = np.asarray(sigma_deg, dtype=np.float64).reshape(-1)
    if sigma_m.shape != (3,) or sigma_deg.shape != (3,):
        raise ValueError(
            f"sample_perturbations: sigma_m and sigma_deg must be (3,), got {sigma_m.shape} "
            f"and {sigma_deg.shape}"
        )
    if np.any(sigma_m < 0) or np.any(sigma_deg < 0):
        raise ValueError(f"sample_perturbations: negative sigma {sigma_m}, {sigma_deg}")
    if n_trials < 0:
        raise ValueError(f"sample_perturbations: n_trials must be >= 0, got {n_trials}")
    scale = np.concatenate([sigma_m, np.deg2rad(sigma_deg)])
    z = np.empty((n_trials, 6))
    for row, trial in enumerate(range(first_trial, first_trial + n_trials)):
        z[row] = np.random.default_rng(trial_seed(seed, sequence, frame, trial)).standard_normal(6)
    return z * scale


def initial_poses(xi: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """Initial poses T_init = exp(xi) @ T_gt (left perturbation, as the paper writes it).

    With a local map in the reference scan's frame, T_gt = I and exp(xi) turns the scan about
    the sensor.

    Parameters
    ----------
    xi : (n, 6) perturbations [u (m); omega (rad)].
    T_gt : (4, 4) ground-truth T_map_scan.

    Returns
    -------
    (n, 4, 4) T_map_scan initial poses.
    """
    xi = np.asarray(xi, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    if xi.ndim != 2 or xi.shape[1] != 6:
        raise ValueError(f"initial_poses: xi must be (n, 6), got {xi.shape}")
    if T_gt.shape != (4, 4):
        raise ValueError(f"initial_poses: T_gt must be (4, 4), got {T_gt.shape}")
    return se3_exp(xi) @ T_gt
