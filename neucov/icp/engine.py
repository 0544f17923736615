"""What every ICP engine takes and returns.

Frames: the scan points are in the scan's own LiDAR frame; the map points and normals are in the
map frame (for a local map, the frame of the reference scan). A pose T_map_scan moves scan points
into the map frame: p_map = R p_scan + t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from pydantic import Field, model_validator

from neucov.sections import _Section


class IcpConfig(_Section):
    """Point-to-plane ICP (the reference is Open3D's registration_icp), the settings every
    engine takes.

    ``engine``: which engine neucov.generation.job.make_engine builds (the engines ignore it).
    ``max_correspondence_m``: a scan point pairs with its nearest map point only within this
    distance. ``max_iterations``: iteration limit (Open3D ICPConvergenceCriteria.max_iteration).
    ``relative_fitness``, ``relative_rmse``: stop when both change by less than these between
    iterations. ``coarse_stride``: 0 (the default) runs every trial as Open3D's loop; k >= 2 lets
    the fast engine's native kernel first iterate on every k-th scan point until an update moves
    less than 5 mm and 0.0002 rad, then run Open3D's loop from there, and run a trial again from
    its start as Open3D's loop when that does not converge within max_iterations (the trials
    Open3D stops at its cap while still moving). Faster in the paper regime's metre-scale starts;
    no longer bit-identical to Open3D, so BENCHMARKS.md measures its agreement ("A coarse phase").
    It changes results, so it is in the config hash when it is not 0; a trial's iteration count
    is then that of its last Open3D loop, not of the coarse phase.

    The paper does not give the maximum correspondence distance. 1 m (the map voxel size) is
    used: at 2 m, scan points on surfaces the map lacks pair with wrong map points and bias the
    minimum itself (measured on the simulator's sparse street, 0.6 m off from the truth even when
    ICP starts at the truth), while at 1 m the minimum stays within centimetres and trials that
    start too far off show up in `frac_off` instead.
    """

    engine: Literal["open3d", "fast"] = "open3d"
    max_correspondence_m: float = Field(1.0, gt=0)
    max_iterations: int = Field(30, ge=1)
    relative_fitness: float = Field(1e-6, ge=0)
    relative_rmse: float = Field(1e-6, ge=0)
    coarse_stride: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _coarse_needs_fast(self) -> IcpConfig:
        if self.coarse_stride == 1:
            raise ValueError("coarse_stride 1 is the whole scan: use 0 (off) or k >= 2")
        if self.coarse_stride and self.engine != "fast":
            raise ValueError(
                f"coarse_stride={self.coarse_stride} runs only in the fast engine's native "
                f"kernel, and engine is {self.engine!r}: set icp.engine=fast or coarse_stride=0"
            )
        return self


@dataclass(frozen=True)
class IcpProblem:
    """One scan against one map, shared by all trials.

    scan_points : (N, 3) float64, scan frame, already down-sampled.
    map_points : (M, 3) float64, map frame.
    map_normals : (M, 3) float64 unit normals of the map points.
    """

    scan_points: np.ndarray
    map_points: np.ndarray
    map_normals: np.ndarray

    def __post_init__(self) -> None:
        for name in ("scan_points", "map_points", "map_normals"):
            a = getattr(self, name)
            if a.ndim != 2 or a.shape[1] != 3:
                raise ValueError(f"IcpProblem.{name}: expected shape (K, 3), got {a.shape}")
        if len(self.map_points) != len(self.map_normals):
            raise ValueError(
                f"IcpProblem: {len(self.map_points)} map points but {len(self.map_normals)} normals"
            )


@dataclass(frozen=True)
class IcpBatchResult:
    """Results of n trials.

    T_map_scan : (n, 4, 4) final poses.
    fitness : (n,) inlier correspondences / scan points, at the final pose.
    inlier_rmse : (n,) metres, RMS point-to-point distance of the inliers (Open3D's definition).
    iterations : (n,) int, ICP iterations run.
    """

    T_map_scan: np.ndarray
    fitness: np.ndarray
    inlier_rmse: np.ndarray
    iterations: np.ndarray


class IcpEngine(Protocol):
    """An engine registers a batch of initial poses of one problem."""

    name: str

    def register(self, problem: IcpProblem, T_map_scan_init: np.ndarray) -> IcpBatchResult:
        """T_map_scan_init : (n, 4, 4) initial poses; returns the n results in the same order."""
        ...
