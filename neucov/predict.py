"""The covariance of one scan against a prior map: what a user with a scan and a map gets.

`predict_covariance` registers the scan against the map from an initial pose (point-to-plane
ICP, the engine the configuration names), evaluates the closed forms at the ICP result (the
Gauss-Newton Hessian's sigma^2 H^-1 and Censi's, `neucov.generation.closed_forms`) and, given a
model, its predicted covariance (a hybrid model takes the Hessian closed form, exactly as in
training). Every covariance is of the error xi in T_hat = T exp(xi), scan frame, [u; omega],
[m^2, rad^2].

The map comes as points in the world frame (`prior_map_from_points`: voxel-reduced and given
normals as generation reduces a local map) or from a dataset's neighbouring scans
(`prior_map_from_dataset`: the local prior map generation builds for that frame).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neucov.errors import DataError
from neucov.generation.localmap import LocalMapConfig
from neucov.icp.engine import IcpConfig, IcpProblem


@dataclass(frozen=True)
class PriorMap:
    """A prior map in the world frame.

    points_world : (M, 3) float64 metres; normals_world : (M, 3) unit normals.
    source : where it came from (a file, or "dataset:sequence:frame").
    """

    points_world: np.ndarray
    normals_world: np.ndarray
    source: str


@dataclass(frozen=True)
class PredictionResult:
    """One scan's pose and covariances.

    T_world_scan : (4, 4) the ICP result; T_world_scan_init : (4, 4) where ICP started.
    fitness : inlier fraction at the result; inlier_rmse : metres; iterations : ICP iterations.
    cov_hessian, cov_censi : (6, 6) the closed forms at T_world_scan, scan frame, [u; omega].
    cov_model : (6, 6) the model's covariance, or None without a model.
    model_uri : the model's name (None without one); variant : "scan" or "hybrid".
    n_scan_points, n_map_points : the reduced scan and the map ICP used.
    """

    T_world_scan: np.ndarray
    T_world_scan_init: np.ndarray
    fitness: float
    inlier_rmse: float
    iterations: int
    cov_hessian: np.ndarray
    cov_censi: np.ndarray
    cov_model: np.ndarray | None
    model_uri: str | None
    variant: str | None
    n_scan_points: int
    n_map_points: int


def _points(points: np.ndarray, what: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise DataError(f"{what}: expected points of shape (N, 3) or (N, 4), got {points.shape}")
    points = points[:, :3]
    return points[np.all(np.isfinite(points), axis=1)]


def prior_map_from_points(
    points_world: np.ndarray, settings: LocalMapConfig, source: str = "points"
) -> PriorMap:
    """A map from raw world points: voxel-reduced at ``settings.map_voxel_m``, normals from
    Open3D's hybrid search (``normal_radius_m``, ``normal_max_nn``), as generation's local map.
    The normals' sign is arbitrary here (the closed forms and point-to-plane ICP do not depend
    on it)."""
    import open3d as o3d

    points = _points(points_world, f"map {source}")
    if len(points) < 7:
        raise DataError(f"the map has {len(points)} finite points, ICP needs more than 6", source)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud = cloud.voxel_down_sample(settings.map_voxel_m)
    cloud.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(settings.normal_radius_m, settings.normal_max_nn)
    )
    return PriorMap(
        np.asarray(cloud.points, dtype=np.float64),
        np.asarray(cloud.normals, dtype=np.float64),
        source,
    )


def prior_map_from_dataset(reader, frame: int, settings: LocalMapConfig, seed: int) -> PriorMap:
    """The local prior map generation builds for ``frame`` of a sequence (its neighbours at their
    mapping poses, `neucov.generation.localmap.ProblemBuilder`), in the world frame."""
    from neucov.generation.localmap import ProblemBuilder, build_local_map

    builder = ProblemBuilder(reader, settings, seed)
    neighbours = builder.neighbours(int(frame))
    if neighbours is None:
        raise DataError(
            f"no local map: the frames around it (-{settings.n_prev}..+{settings.n_next}) are "
            f"not all there (edge policy {settings.edge_policy!r})",
            frame=frame,
        )
    scans = {f: p for f in neighbours if (p := builder.scan(f)) is not None and len(p)}
    if not scans:
        raise DataError("no readable neighbour scan for the local map", frame=frame)
    poses = {f: builder.map_pose(f) for f in scans}
    T_world_ref = np.asarray(reader.pose(int(frame)), dtype=np.float64)
    poses[int(frame)] = T_world_ref
    local = build_local_map(int(frame), scans, poses, list(scans), settings)
    R, t = T_world_ref[:3, :3], T_world_ref[:3, 3]
    return PriorMap(local.points @ R.T + t, local.normals @ R.T, f"{reader.sequence}:{int(frame)}")


def read_point_cloud(path: str | Path) -> np.ndarray:
    """(N, 3) or (N, 4) points of a KITTI .bin (float32 x, y, z, r), a .npy of shape (N, 3|4),
    or any cloud Open3D reads (.pcd, .ply, .xyz, ...)."""
    path = Path(path)
    if not path.is_file():
        raise DataError("no point cloud file there", path=path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        size = path.stat().st_size
        if size % 16:
            raise DataError(f"size {size} bytes is not float32 x, y, z, r records", path=path)
        return np.fromfile(path, dtype="<f4").reshape(-1, 4).astype(np.float64)
    if suffix == ".npy":
        try:
            points = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise DataError(f"not a plain numeric array: {exc}", path=path) from None
        if points.ndim != 2 or points.shape[1] not in (3, 4):
            raise DataError(f"expected shape (N, 3) or (N, 4), got {points.shape}", path=path)
        return points.astype(np.float64)
    import open3d as o3d

    # Quiet whatever level the process left Open3D's log at: stdout carries the result (JSON).
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, dtype=np.float64)
    if len(points) == 0:
        raise DataError("Open3D read no point from it", path=path)
    return points


def predict_covariance(
    points_scan: np.ndarray,
    map_points_world: np.ndarray | PriorMap,
    T_world_scan_init: np.ndarray,
    model=None,
    icp: IcpConfig | None = None,
    local_map: LocalMapConfig | None = None,
    reflectance: np.ndarray | None = None,
    engine_factory: Callable | None = None,
) -> PredictionResult:
    """ICP pose, closed forms and (with ``model``) the learned covariance of one scan.

    Parameters
    ----------
    points_scan : (N, 3) or (N, 4) raw scan, LiDAR frame, metres (a 4th column is reflectance
        when ``reflectance`` is not given).
    map_points_world : (M, 3) raw map points, world frame (reduced with ``local_map``), or a
        PriorMap.
    T_world_scan_init : (4, 4) where ICP starts.
    model : a `neucov.learning.predictor.ScanCovarianceModel` (None: closed forms only).
    icp, local_map : the settings (defaults: the paper's); ``local_map.scan_voxel_m`` reduces
        the scan for ICP, its map fields reduce raw map points.
    engine_factory : (IcpConfig) -> IcpEngine (default `neucov.icp.factory.make_engine`).
    """
    from neucov.generation.closed_forms import censi_covariance, hessian_covariance
    from neucov.generation.localmap import MIN_SCAN_POINTS, voxel_down_sample
    from neucov.icp.factory import make_engine

    icp = icp or IcpConfig()
    local_map = local_map or LocalMapConfig()
    raw = np.asarray(points_scan, dtype=np.float64)
    scan = _points(raw, "scan")
    if reflectance is None and raw.ndim == 2 and raw.shape[1] == 4:
        reflectance = raw[np.all(np.isfinite(raw[:, :3]), axis=1), 3]
    T_init = np.asarray(T_world_scan_init, dtype=np.float64)
    if T_init.shape != (4, 4) or not np.all(np.isfinite(T_init)):
        raise DataError(f"T_world_scan_init must be a finite (4, 4) pose, got {T_init.shape}")
    prior = (
        map_points_world
        if isinstance(map_points_world, PriorMap)
        else prior_map_from_points(map_points_world, local_map)
    )
    reduced = voxel_down_sample(scan, local_map.scan_voxel_m)
    if len(reduced) < MIN_SCAN_POINTS:
        raise DataError(
            f"the scan has {len(reduced)} points after the {local_map.scan_voxel_m} m voxel "
            f"reduction; ICP needs at least {MIN_SCAN_POINTS}"
        )
    problem = IcpProblem(reduced, prior.points_world, prior.normals_world)
    engine = (engine_factory or make_engine)(icp)
    result = engine.register(problem, T_init[None])
    T_world_scan = np.asarray(result.T_map_scan[0], dtype=np.float64)
    if not np.all(np.isfinite(T_world_scan)):
        raise DataError(f"the ICP result is not finite: {T_world_scan.tolist()}")
    hessian = hessian_covariance(problem, T_world_scan, icp.max_correspondence_m).cov
    censi = censi_covariance(problem, T_world_scan, icp.max_correspondence_m).cov
    cov_model = None
    if model is not None:
        refl = None if reflectance is None else np.clip(reflectance, 0.0, 1.0)
        if model.closed_form_input not in (None, "hessian"):
            raise DataError(
                f"the model takes the {model.closed_form_input!r} covariance at the ICP result, "
                "which needs the map's scans (neucov.generation.regrid); neucov predict has the "
                "reduced prior map only: use a scan-only or Hessian hybrid model here"
            )
        C = hessian[None] if model.closed_form_input is not None else None
        cov_model = np.asarray(model.predict([(scan, refl)], C), dtype=np.float64)[0]
    return PredictionResult(
        T_world_scan=T_world_scan,
        T_world_scan_init=T_init,
        fitness=float(result.fitness[0]),
        inlier_rmse=float(result.inlier_rmse[0]),
        iterations=int(result.iterations[0]),
        cov_hessian=hessian,
        cov_censi=censi,
        cov_model=cov_model,
        model_uri=None if model is None else getattr(model, "uri", None),
        variant=None
        if model is None
        else ("scan" if model.closed_form_input is None else "hybrid"),
        n_scan_points=len(reduced),
        n_map_points=len(prior.points_world),
    )
