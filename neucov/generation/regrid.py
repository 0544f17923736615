"""ICP of a scan against its prior map on shifted voxel grids: the part of the measurement's
error that is the voxel grids', found at the ICP result without ground truth.

The prior map (``map_voxel_m``) and the reduced scan (``scan_voxel_m``) are voxel centroids, so
point-to-plane ICP's optimum moves with where the voxel faces fall. On the demo's training
drives most of a scan's error against its map is of this kind: it changes when the grids move
(scripts/voxel_grids.py; docs/science.md, "The voxel grids' share of the error"). A predictor
that reads the scan and the map on their usual grids cannot see it, but it can be measured:

    T = T_true Exp(e)        the ICP result on the standard grids (Open3D's anchors)
    T_k = T_true Exp(b_k)    ICP from T on grid phases k = 1..n (the same map points)
    delta_k = Log(T^-1 T_k) ~= b_k - e

so d = mean_k delta_k ~= mean_k b_k - e points from the measurement to the grids' average, and
-d is the grid-specific part of e, up to the average's own error, which no scan shows.
:func:`regrid_covariance` is d d^T + S / n (S the offsets' sample covariance: d's own sampling
error, which also keeps the matrix full rank); the filter's ``regrid_icp`` strategy adds a share
of the fixed covariance for the rest (`kalman.regrid_residual`). Twists are [u; omega], scan
frame.
"""

from __future__ import annotations

import zlib

import numpy as np

from neucov.generation.localmap import ProblemBuilder
from neucov.icp.engine import IcpEngine
from neucov.lie import se3_exp, se3_inv, se3_log

#: Tag of the grid phases' random stream (beside mapping_pose's and the trials').
_GRID_TAG = 0x67726964


def grid_phases(
    seed: int, sequence: str, frame: int, n: int, map_voxel_m: float, scan_voxel_m: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` (map grid, scan grid) phases, each (3,) uniform in [0, voxel)^3 metres, from a
    generator seeded by (seed, sequence, frame): the same for every run that asks."""
    rng = np.random.default_rng([int(seed), zlib.crc32(sequence.encode()), int(frame), _GRID_TAG])
    return [(rng.uniform(0.0, map_voxel_m, 3), rng.uniform(0.0, scan_voxel_m, 3)) for _ in range(n)]


def regrid_offsets(
    builder: ProblemBuilder,
    frame: int,
    T_map_scan: np.ndarray,
    engine: IcpEngine,
    n: int,
    seed: int,
    draw: int = 0,
) -> np.ndarray:
    """(n, 6) delta_k = Log(T^-1 T_k): where ICP from ``T_map_scan`` (the pose ICP returned, in
    the local map's frame) ends on each of ``n`` grid phases of the frame's map draw ``draw``
    (`grid_phases`), relative to where it started; [u; omega], scan frame."""
    if n < 2:
        raise ValueError(f"regrid_offsets: n must be >= 2, got {n}")
    T = np.asarray(T_map_scan, dtype=np.float64)
    T_inv = se3_inv(T)
    lm = builder.settings
    out = np.empty((n, 6))
    phases = grid_phases(seed, builder.reader.sequence, frame, n, lm.map_voxel_m, lm.scan_voxel_m)
    for k, grid in enumerate(phases):
        problem = builder.build(frame, draw, grid).problem
        out[k] = se3_log(T_inv @ engine.register(problem, T[None]).T_map_scan[0])
    return out


def regrid_covariance(offsets: np.ndarray) -> np.ndarray:
    """(6, 6) d d^T + S / n of (n >= 2, 6) `regrid_offsets` (d their mean, S their sample
    covariance): the grid-specific part of the measurement's error as a covariance (module
    docstring)."""
    x = np.asarray(offsets, dtype=np.float64).reshape(-1, 6)
    if len(x) < 2:
        raise ValueError(f"regrid_covariance: needs >= 2 offsets, got {len(x)}")
    d = x.mean(axis=0)
    return np.outer(d, d) + np.cov(x.T) / len(x)


def grid_mean_pose(T_map_scan: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(4, 4) T Exp(mean delta): the ICP result averaged over the grid phases."""
    d = np.asarray(offsets, dtype=np.float64).reshape(-1, 6).mean(axis=0)
    return np.asarray(T_map_scan, dtype=np.float64) @ se3_exp(d)
