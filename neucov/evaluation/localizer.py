"""Map-based localisation of one scan: point-to-plane ICP of the reduced scan against a prior map.

The map of scan k is built as in dataset generation (neucov.generation.localmap): the n_prev
previous and n_next next scans moved with ground truth into scan k's LiDAR frame, voxel-reduced,
with normals. It is therefore a prior map made from ground truth, and ICP runs in the map frame
of k:

    T_init_local = T_gt_k^-1 @ T_pred_k         (the predicted pose, expressed in the map frame)
    T_hat_local  = ICP(scan_k, map_k, T_init_local)
    T_meas_world = T_gt_k @ T_hat_local

which is the same problem as ICP against the map in world coordinates, with small coordinates.
The measurement's error log(T_gt^-1 T_meas) is the covariances table's error convention.

A prior map made from ground truth is a toy: real maps come from a mapping trajectory with its
own errors. With the local map's ``pose_noise_m`` / ``pose_noise_deg`` every scan f gets one noisy
mapping pose T_map_f = T_gt_f Exp(n_f), n_f ~ N(0, diag(sigma^2)) seeded by (seed, sequence, f),
used by every map that holds scan f; the map of k is anchored at k's true pose, so its scans are
misplaced by their mapping errors relative to it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from neucov.datasets.reader import SequenceReader
from neucov.errors import ConfigError, DataError
from neucov.generation import (
    LocalMapConfig,
    ProblemBuilder,
    censi_covariance,
    hessian_covariance,
    regrid_covariance,
    regrid_offsets,
)
from neucov.icp.engine import IcpEngine, IcpProblem
from neucov.lie import se3_inv

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IcpMeasurement:
    """One ICP pose measurement.

    frame : the scan.
    T_world_velo : (4, 4) measured LiDAR pose.
    T_init_world_velo : (4, 4) the pose ICP started from.
    fitness : inlier fraction at the result; inlier_rmse : metres; iterations : ICP iterations.
    """

    frame: int
    T_world_velo: np.ndarray
    T_init_world_velo: np.ndarray
    fitness: float
    inlier_rmse: float
    iterations: int


class MapLocalizer:
    """Registers scans of one sequence against their prior local maps; maps are built once.

    Parameters
    ----------
    reader : the sequence (scans and ground-truth poses).
    engine : the ICP engine (neucov.icp.factory.make_engine builds the one cfg.icp names).
    settings : the local-map settings of generation (the same maps, the same reduced scan),
        including the noise of the mapping poses (module docstring).
    seed : seeds the mapping-pose noise.
    max_correspondence_m : the closed forms' correspondence radius (:meth:`closed_form`; cfg.icp's,
        as dataset generation uses).
    """

    def __init__(
        self,
        reader: SequenceReader,
        engine: IcpEngine,
        settings: LocalMapConfig,
        seed: int,
        max_correspondence_m: float = 1.0,
    ):
        self.reader = reader
        self.engine = engine
        self.settings = settings
        self.seed = seed
        self.max_correspondence_m = float(max_correspondence_m)
        self.builder = ProblemBuilder(reader, settings, seed)
        self._problems: dict[int, IcpProblem | None] = {}
        self._prior = None  # (frame, PriorMap) of the last map-aware prediction
        self._regrid: dict[tuple[int, bytes], np.ndarray] = {}  # (frame, pose) -> regrid

    def map_pose(self, frame: int) -> np.ndarray:
        """(4, 4) the mapping pose T_world_velo of a scan: ground truth, with the configured
        seeded noise (the same in every map, generation's too)."""
        return self.builder.map_pose(frame)

    def problem(self, frame: int) -> IcpProblem | None:
        """The reduced scan and its local map (map frame = scan k's frame), built as dataset
        generation builds it; None when the frame has no map, or when its problem cannot be
        built (a scan that does not read, too few points: logged, the frame gets no
        measurement)."""
        if frame not in self._problems:
            problem = None
            if self.builder.neighbours(frame) is not None and self.reader.has_scan(frame):
                try:
                    problem = self.builder.build(frame).problem
                except DataError as exc:
                    log.warning("sequence %s: no measurement: %s", self.reader.sequence, exc)
            self._problems[frame] = problem
        return self._problems[frame]

    def has_map(self, frame: int) -> bool:
        """Whether frame k has a scan and a local map (so it gets a measurement)."""
        return self.problem(frame) is not None

    def measure(self, frame: int, T_pred_world_velo: np.ndarray) -> IcpMeasurement | None:
        """ICP of scan `frame` from the predicted pose; None when the frame has no map.

        Parameters
        ----------
        frame : the scan.
        T_pred_world_velo : (4, 4) predicted LiDAR pose, the ICP initial guess.

        Raises
        ------
        DataError : the prediction or the ICP result is not finite.
        """
        T_pred = np.asarray(T_pred_world_velo, dtype=float)
        if T_pred.shape != (4, 4) or not np.isfinite(T_pred).all():
            raise DataError(
                f"predicted pose is not a finite (4, 4): {T_pred.tolist()}", frame=frame
            )
        problem = self.problem(frame)
        if problem is None:
            return None
        T_gt = self.reader.pose(frame)
        T_init_local = se3_inv(T_gt) @ T_pred
        result = self.engine.register(problem, T_init_local[None])
        T_meas = T_gt @ result.T_map_scan[0]
        if not np.isfinite(T_meas).all():
            raise DataError(f"ICP result is not finite: {T_meas.tolist()}", frame=frame)
        return IcpMeasurement(
            frame=int(frame),
            T_world_velo=T_meas,
            T_init_world_velo=T_pred,
            fitness=float(result.fitness[0]),
            inlier_rmse=float(result.inlier_rmse[0]),
            iterations=int(result.iterations[0]),
        )

    def closed_form(self, measurement: IcpMeasurement, method: str) -> np.ndarray:
        """(6, 6) a covariance at the measurement's ICP result, scan frame, [u; omega]: the
        closed form "hessian" or "censi" (neucov.generation.closed_forms), or "regrid", the
        grid-specific part of the error from ICP on local_map.grid_shifts shifted voxel grids of
        the same map (neucov.generation.regrid; kept per frame and pose, as every strategy of
        the shared measurements asks for the same ones).

        Only what a deployed system has enters: the scan, its map and the pose ICP returned. The
        map frame is anchored at the true pose, but these depend on the scan's pose relative to
        the map alone, so they equal those computed in world coordinates at T_world_velo.
        """
        methods = {"hessian": hessian_covariance, "censi": censi_covariance}
        known = sorted([*methods, "regrid"])
        if method not in known:
            raise ValueError(f"closed_form: method must be one of {known}, got {method}")
        problem = self.problem(measurement.frame)
        if problem is None:
            raise DataError("no local map for the closed form", frame=measurement.frame)
        T_local = se3_inv(self.reader.pose(measurement.frame)) @ measurement.T_world_velo
        if method == "regrid":
            key = (measurement.frame, T_local.tobytes())
            if key not in self._regrid:
                shifts = self.settings.grid_shifts
                if shifts < 2:
                    raise ConfigError("the regrid covariance needs local_map.grid_shifts >= 2")
                offsets = regrid_offsets(
                    self.builder, measurement.frame, T_local, self.engine, shifts, self.seed
                )
                self._regrid[key] = regrid_covariance(offsets)
            return self._regrid[key].copy()
        return methods[method](problem, T_local, self.max_correspondence_m).cov

    def map_input(self, measurement: IcpMeasurement):
        """A map-aware model's input at the measurement: the frame's prior map and the pose ICP
        returned, in the local map's frame (`neucov.learning.map_features.MapInput`); like the
        closed forms, the features depend only on the scan's pose relative to the map."""
        from neucov.learning import MapInput, PriorMap

        problem = self.problem(measurement.frame)
        if problem is None:
            raise DataError("no local map for the map features", frame=measurement.frame)
        T_local = se3_inv(self.reader.pose(measurement.frame)) @ measurement.T_world_velo
        if self._prior is None or self._prior[0] != measurement.frame:  # its search tree, once
            self._prior = (measurement.frame, PriorMap(problem.map_points, problem.map_normals))
        return MapInput(self._prior[1], T_local, self.max_correspondence_m)

    def frames_with_map(self, frames: Sequence[int]) -> list[int]:
        """The frames of `frames` that get a measurement."""
        return [f for f in frames if self.has_map(f)]
