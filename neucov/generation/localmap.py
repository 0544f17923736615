"""The local map of a reference scan k: its neighbouring scans, merged, reduced, with normals.

The map is expressed in scan k's own LiDAR frame ("map frame" = reference LiDAR frame): a point
p_j of scan j lands at p_k = T_world_velo[k]^-1 T_world_velo[j] p_j. Why: the Monte Carlo trials
start ICP from T = exp(xi) T_gt, and exp(xi) rotates about the origin of the frame the poses are
written in. In scan k's frame the origin is the sensor, so a 5 deg perturbation turns the scan
about the sensor, as the paper intends; in the world frame the origin can be hundreds of metres
away and the same 5 deg would also shift the scan by tens of metres. With this choice the
ground-truth pose of the scan in the map is T_gt = I, and coordinates stay small (no loss of
float precision far from the world origin).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Literal, get_args

import numpy as np
from pydantic import Field, model_validator

from neucov.errors import ConfigError, DataError
from neucov.icp.engine import IcpProblem
from neucov.lie import se3_inv
from neucov.sections import _Section

log = logging.getLogger(__name__)

EdgePolicy = Literal["skip", "partial"]
EDGE_POLICIES: tuple[str, ...] = get_args(EdgePolicy)


class LocalMapConfig(_Section):
    """Local map of a reference scan (paper: 20 previous, 10 next, 1 m map, 0.1 m scan).

    ``n_prev``, ``n_next``: the scans before and after the reference that form its map
    (:func:`local_map_frames`); ``map_voxel_m``: voxel size of the merged map; ``scan_voxel_m``:
    voxel size of the reference scan ICP registers; ``normal_radius_m``, ``normal_max_nn``:
    Open3D's KDTreeSearchParamHybrid for the map's normals; ``edge_policy``: "skip" or
    "partial", what a frame near a sequence's ends gets (:func:`local_map_frames`).

    ``pose_noise_m`` / ``pose_noise_deg``: the map is a prior map built from a noisy mapping
    trajectory (:func:`mapping_pose`), not from ground truth; generation and the Kalman filter's
    localizer build the same map, so the covariance describes ICP against the map the filter
    uses. 0 (the paper) builds maps from ground truth.

    ``map_draws``: how many realisations of that prior map a scan's trials are spread over
    (trial i registers against draw i mod map_draws). Draw 0 is the map the filter's localizer
    builds; draws 1.. are other mapping trajectories of the same noise. With one draw (the
    default) a scan's Y in the deployment regime is mostly b b^T, one draw of its error b
    against that one map (98% of Y's diagonal on average over the study's training scans, the
    start spread the rest), which no input of a predictor shows; with several, Y estimates
    E[b b^T | scan], the covariance the filter meets over a drive. Needs pose noise, and at
    least one trial per draw.

    ``rerender_noise``: on a simulated sequence, draws 1.. also register another realisation of
    the reference scan's own sensor noise (range noise, dropouts) on the same rays
    (`neucov.sim.ScanRenderer`), since a real scan's noise is as unknown to a predictor as its
    map's error; draw 0 keeps the scan on disk. Needs map_draws > 1 and a sequence written by
    the simulator.

    ``grid_shifts``: at each scan's ICP result (draw 0, the filter's map), ICP on this many
    shifted phases of the map's and the scan's voxel grids, whose offsets give the covariance
    column ``cov_regrid_icp`` and the filter's ``regrid_icp`` strategy
    (`neucov.generation.regrid`); 0 (the default) computes neither, else at least 2.
    """

    n_prev: int = Field(20, ge=0)
    n_next: int = Field(10, ge=0)
    map_voxel_m: float = Field(1.0, gt=0)
    scan_voxel_m: float = Field(0.1, gt=0)
    normal_radius_m: float = Field(3.0, gt=0)
    normal_max_nn: int = Field(30, ge=3)
    edge_policy: EdgePolicy = "skip"
    pose_noise_m: float = Field(0.0, ge=0)
    pose_noise_deg: float = Field(0.0, ge=0)
    map_draws: int = Field(1, ge=1)
    rerender_noise: bool = False
    grid_shifts: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _draws_need_noise(self) -> LocalMapConfig:
        if self.map_draws > 1 and self.pose_noise_m == 0 and self.pose_noise_deg == 0:
            raise ValueError(
                f"map_draws {self.map_draws} needs pose_noise_m or pose_noise_deg > 0: "
                "without mapping noise every draw is the same map"
            )
        if self.rerender_noise and self.map_draws == 1:
            raise ValueError(
                "rerender_noise redraws the scan's noise for map draws 1..: it needs map_draws > 1"
            )
        if self.grid_shifts == 1:
            raise ValueError("grid_shifts must be 0 (none) or >= 2: one offset has no spread")
        return self

    @property
    def n_requested(self) -> int:
        """Frames a full map merges (n_prev + n_next); a map of fewer is `partial`."""
        return self.n_prev + self.n_next


@dataclass(frozen=True)
class LocalMap:
    """A local map in the frame of its reference scan.

    reference_frame : k, the scan the map is built for (never part of the map).
    points : (M, 3) float64 metres, in scan k's LiDAR frame, voxel centroids.
    normals : (M, 3) float64 unit normals, oriented towards scan k's sensor (the origin).
    frames_used : the frames merged into the map, ascending.
    n_scans_used : len(frames_used).
    edge_policy : "skip" or "partial", how the frames were chosen near a sequence's ends.
    partial : True when fewer frames than requested were available.
    normal_radius_m : the normals' search radius.
    """

    reference_frame: int
    points: np.ndarray
    normals: np.ndarray
    frames_used: tuple[int, ...]
    n_scans_used: int
    edge_policy: str
    partial: bool
    normal_radius_m: float

    @cached_property
    def n_default_normals(self) -> int:
        """Map points with fewer than 3 points (themselves included) within the normal radius;
        Open3D cannot fit a plane there and sets the normal to +z (then flipped towards the
        sensor), so these normals are arbitrary. Counted on first use (a KD-tree query that a
        map built only for its trials does not need)."""
        from scipy.spatial import cKDTree

        n_near = cKDTree(self.points).query_ball_point(
            self.points, self.normal_radius_m, return_length=True
        )
        return int(np.sum(n_near < 3))


def _as_points(points: np.ndarray, what: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{what}: expected points of shape (N, 3), got {points.shape}")
    return points


def voxel_down_sample(
    points: np.ndarray, voxel_m: float, grid_shift_m: np.ndarray | None = None
) -> np.ndarray:
    """Open3D's voxel_down_sample: one point per occupied voxel, the centroid of its points.

    Open3D anchors the grid at the cloud's minimum corner less half a voxel, so the result
    depends on the frame the points are given in; the pipeline always reduces in the map frame
    (scan k's frame).

    Parameters
    ----------
    points : (N, 3) float64 metres.
    voxel_m : voxel edge length in metres, > 0.
    grid_shift_m : (3,) optional: put the voxel faces at x = shift + n * voxel_m (per axis)
        instead of Open3D's anchor (`neucov.generation.regrid`). Open3D still does the work: one
        extra point, more than a voxel below the cloud and alone in its voxel, sets the anchor,
        and its own voxel is dropped from the result.

    Returns
    -------
    (K, 3) float64 voxel centroids, K <= N.
    """
    import open3d as o3d

    points = _as_points(points, "voxel_down_sample")
    if not voxel_m > 0:
        raise ValueError(f"voxel_down_sample: voxel_m must be > 0, got {voxel_m}")
    if len(points) == 0:
        return points.copy()
    anchor = None
    if grid_shift_m is not None:
        shift = np.asarray(grid_shift_m, dtype=np.float64).reshape(3)
        # Faces at anchor - voxel/2 + n voxel = shift + m voxel, at least 2 voxels below the cloud.
        low = points.min(axis=0) - 2 * voxel_m
        anchor = shift + 0.5 * voxel_m + voxel_m * np.floor((low - shift - 0.5 * voxel_m) / voxel_m)
        points = np.vstack([anchor[None], points])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    out = np.asarray(cloud.voxel_down_sample(voxel_m).points, dtype=np.float64)
    if anchor is not None:
        out = out[~(out == anchor).all(axis=1)]  # the anchor's voxel holds the anchor alone
    return out


def mapping_pose(
    T_world_velo: np.ndarray,
    seed: int,
    sequence: str,
    frame: int,
    sigma_m: float,
    sigma_rad: float,
    draw: int = 0,
) -> np.ndarray:
    """(4, 4) the pose a scan has in a prior map built from a noisy mapping trajectory:
    T_world_velo Exp(n), n ~ N(0, diag(sigma_m^2 x 3, sigma_rad^2 x 3)), [u; omega], drawn from a
    generator seeded by (seed, sequence, frame, draw), so every map that holds the scan
    (generation's and the filter's alike) places it the same way. ``draw`` 0 is the prior map
    the filter uses; draws 1.. are independent realisations of it (`LocalMapConfig.map_draws`).
    sigma 0 returns the pose itself.
    """
    T = np.asarray(T_world_velo, dtype=np.float64)
    if sigma_m == 0 and sigma_rad == 0:
        return T
    import zlib

    from neucov.lie import se3_exp

    key = [int(seed), zlib.crc32(sequence.encode()), int(frame), 0x6D6170]
    rng = np.random.default_rng(key + [int(draw)] if draw else key)
    sigma = np.array([sigma_m] * 3 + [sigma_rad] * 3, dtype=np.float64)
    return T @ se3_exp(rng.standard_normal(6) * sigma)


def local_map_frames(
    k: int,
    available_frames: Iterable[int],
    n_prev: int,
    n_next: int,
    edge_policy: str,
) -> list[int] | None:
    """The frames whose scans form the local map of frame k: k-n_prev..k-1 and k+1..k+n_next.

    Parameters
    ----------
    k : reference frame (never returned).
    available_frames : frames that have both a scan and a pose.
    n_prev, n_next : the paper's x = 20 previous and y = 10 next scans.
    edge_policy : "skip": None unless every requested frame is available (near a sequence's
        ends, or around a missing scan, the frame is skipped, as the paper's fixed-size maps
        imply); "partial": the requested frames that are available, or None when there are none.

    Returns
    -------
    Ascending frame indices, or None when frame k gets no map.
    """
    if edge_policy not in EDGE_POLICIES:
        raise ConfigError(
            f"local_map_frames: edge_policy must be one of {EDGE_POLICIES}, got {edge_policy!r}"
        )
    if n_prev < 0 or n_next < 0:
        raise ConfigError(f"local_map_frames: n_prev {n_prev} and n_next {n_next} must be >= 0")
    available = set(int(f) for f in available_frames)
    wanted = [f for f in range(k - n_prev, k + n_next + 1) if f != k]
    present = [f for f in wanted if f in available]
    if edge_policy == "skip" and len(present) < len(wanted):
        return None
    return present or None


def merge_scans(
    k: int,
    scans_velo: Mapping[int, np.ndarray],
    T_world_velo: Mapping[int, np.ndarray],
    frames: Sequence[int],
) -> np.ndarray:
    """(N, 3) the scans of `frames` merged in scan k's frame, metres (arguments as in
    :func:`build_local_map`, which reduces this cloud)."""
    frames = sorted(int(f) for f in frames)
    if k in frames:
        raise ValueError(f"build_local_map: the reference frame {k} must not be in its own map")
    if not frames:
        raise DataError("build_local_map: no frames to merge", frame=k)
    if k not in T_world_velo:
        raise DataError("build_local_map: the reference frame has no pose", frame=k)
    T_velok_world = se3_inv(np.asarray(T_world_velo[k], dtype=np.float64))
    for j in frames:
        if j not in scans_velo or j not in T_world_velo:
            raise DataError(
                f"build_local_map: map frame {j} of reference {k} has no scan or pose", frame=j
            )
    parts = [_as_points(scans_velo[j], f"build_local_map: scan {j}") for j in frames]
    merged = np.empty((sum(len(p) for p in parts), 3))
    at = 0
    for j, p_j in zip(frames, parts, strict=True):
        # Compose first, transform once: the points never pass through large world coordinates.
        T_k_j = T_velok_world @ np.asarray(T_world_velo[j], dtype=np.float64)
        out = merged[at : at + len(p_j)]
        np.matmul(p_j, T_k_j[:3, :3].T, out=out)
        out += T_k_j[:3, 3]
        at += len(p_j)
    if len(merged) == 0:
        raise DataError(f"build_local_map: the scans of frames {frames} are empty", frame=k)
    return merged


def build_local_map(
    k: int,
    scans_velo: Mapping[int, np.ndarray],
    T_world_velo: Mapping[int, np.ndarray],
    frames: Sequence[int],
    settings: LocalMapConfig,
    grid_shift_m: np.ndarray | None = None,
    merged: np.ndarray | None = None,
) -> LocalMap:
    """Merge the scans of `frames` in scan k's frame, voxel-down-sample, estimate normals.

    Parameters
    ----------
    k : reference frame; needs a pose, its scan is not used.
    scans_velo : frame -> (N_j, 3) float64 points in that scan's LiDAR frame, metres.
    T_world_velo : frame -> (4, 4) LiDAR pose in the world frame.
    frames : frames to merge (from :func:`local_map_frames`); must not contain k.
    settings : map_voxel_m (applied to the merged cloud), normal_radius_m and normal_max_nn (the
        normals), edge_policy (recorded in the result); the map is `partial` when it merges
        fewer than n_prev + n_next frames. The scan voxel and the pose noise are not read here.
    grid_shift_m : (3,) the map's voxel grid at this phase (:func:`voxel_down_sample`); None:
        Open3D's own anchor.
    merged : :func:`merge_scans` of these arguments, when the caller has it already.

    Returns
    -------
    LocalMap in scan k's frame.
    """
    import open3d as o3d

    frames = sorted(int(f) for f in frames)
    if merged is None:
        merged = merge_scans(k, scans_velo, T_world_velo, frames)
    if grid_shift_m is None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(merged))
        cloud = cloud.voxel_down_sample(settings.map_voxel_m)
    else:
        reduced = voxel_down_sample(merged, settings.map_voxel_m, grid_shift_m)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reduced))
    cloud.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(settings.normal_radius_m, settings.normal_max_nn)
    )
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    points = np.asarray(cloud.points, dtype=np.float64)
    normals = np.asarray(cloud.normals, dtype=np.float64)
    return LocalMap(
        reference_frame=int(k),
        points=points,
        normals=normals,
        frames_used=tuple(frames),
        n_scans_used=len(frames),
        edge_policy=settings.edge_policy,
        partial=len(frames) < settings.n_requested,
        normal_radius_m=settings.normal_radius_m,
    )


# Fewer points than this cannot constrain the 6 degrees of freedom of point-to-plane ICP.
MIN_SCAN_POINTS = 6


@dataclass(frozen=True)
class ScanProblem:
    """A reference scan's ICP problem and what it was built from."""

    problem: IcpProblem
    local_map: LocalMap
    n_points_before_reduction: int


class ProblemBuilder:
    """Scan k + its local map -> the ICP problem, for one sequence: the one builder used by
    dataset generation and by the Kalman stage's localizer, so both register the same reduced
    scan against the same prior map.

    A scan is read once while the frames being built need it: ``build`` keeps only the scans of
    its own frame and map, so memory stays at one local map's worth over a shard of any length
    (frames in increasing order read each scan once). A scan that cannot be read is remembered as
    such (and logged), and neighbours without a point are left out of the map (which is then
    partial). The map's scans sit at their mapping poses (`mapping_pose`, seeded by ``seed``),
    anchored at scan k's true pose.

    Parameters
    ----------
    reader : the sequence; settings : the local-map section; seed : the mapping-pose seed.
    available : the frames with a scan (default: every frame of the reader that has one).
    """

    def __init__(
        self,
        reader,
        settings: LocalMapConfig,
        seed: int,
        available: Sequence[int] | None = None,
    ):
        self.reader, self.settings, self.seed = reader, settings, seed
        self.available = (
            list(available)
            if available is not None
            else [f for f in reader.frames if reader.has_scan(f)]
        )
        self.points: dict[int, np.ndarray] = {}
        self.paths: dict[int, object] = {}  # where each scan came from, for error messages
        self.errors: dict[int, Exception] = {}
        self._reduced: tuple[int, np.ndarray] | None = None  # the last frame's reduced scan
        self._merged: tuple[tuple[int, int], np.ndarray] | None = None  # the last map's cloud
        self._renderer = None  # neucov.sim.ScanRenderer, made on first use (rerender_noise)

    def scan(self, frame: int) -> np.ndarray | None:
        """(N, 3) the scan's points, LiDAR frame; None when it does not read."""
        if frame not in self.points and frame not in self.errors:
            try:
                scan = self.reader.scan(frame)
                self.points[frame], self.paths[frame] = scan.points_velo, scan.path
            except DataError as exc:
                log.warning("%s", exc)
                self.errors[frame] = exc
        return self.points.get(frame)

    def rendered(self, frame: int, draw: int) -> np.ndarray:
        """(N, 3) the reference scan of ``frame`` with its sensor noise drawn again for map draw
        ``draw`` (`LocalMapConfig.rerender_noise`), rounded to float32 as a scan on disk is.
        Raises DataError when the sequence was not written by the simulator."""
        if self._renderer is None:
            from neucov.sim import ScanRenderer

            self._renderer = ScanRenderer(self.reader.root, self.reader.sequence)
        points = self._renderer.render(frame, draw).points_velo
        return points.astype(np.float32).astype(np.float64)

    def map_pose(self, frame: int, draw: int = 0) -> np.ndarray:
        """(4, 4) T_world_velo of a scan in the prior map (its mapping pose) of realisation
        ``draw`` (0: the filter's map)."""
        lm = self.settings
        return mapping_pose(
            self.reader.pose(frame), self.seed, self.reader.sequence, frame,
            lm.pose_noise_m, np.deg2rad(lm.pose_noise_deg), draw,
        )  # fmt: skip

    def neighbours(self, frame: int) -> list[int] | None:
        """The frames the map of ``frame`` merges (None: the edge policy gives it no map)."""
        lm = self.settings
        return local_map_frames(frame, self.available, lm.n_prev, lm.n_next, lm.edge_policy)

    def build(
        self, frame: int, draw: int = 0, grid: tuple[np.ndarray, np.ndarray] | None = None
    ) -> ScanProblem:
        """The reduced scan and its local map (map frame = scan k's LiDAR frame) in prior-map
        realisation ``draw`` (0: the map the filter uses); ``grid`` (optional): the phases
        (map grid, scan grid), each (3,) metres, of the two voxel grids (`voxel_down_sample`,
        `neucov.generation.regrid`), else Open3D's anchors.

        Raises the reader's error when the reference scan does not read, and DataError naming
        the frame when it has no map or too few points."""
        lm = self.settings
        scan = self.scan(frame)
        if scan is None:
            raise self.errors[frame]
        neighbours = self.neighbours(frame)
        if neighbours is None:
            raise DataError(f"no local map under edge policy {lm.edge_policy!r}", frame=frame)
        keep = {frame, *neighbours}
        for f in [f for f in self.points if f not in keep]:
            del self.points[f], self.paths[f]
        # Only scans that bring points count: an empty or all-NaN neighbour makes a partial map.
        scans = {f: p for f in neighbours if (p := self.scan(f)) is not None and len(p)}
        if not scans:
            raise DataError("no readable neighbour scan for the local map", frame=frame)
        if not len(scan):
            raise DataError("the reference scan has no finite point", frame=frame)
        poses = {f: self.map_pose(f, draw) for f in scans}
        poses[frame] = self.reader.pose(frame)
        map_shift, scan_shift = (None, None) if grid is None else grid
        # The shifted grids of a frame re-reduce one merged cloud: it is merged once per draw.
        if self._merged is None or self._merged[0] != (frame, draw):
            self._merged = ((frame, draw), merge_scans(frame, scans, poses, list(scans)))
        lmap = build_local_map(
            frame, scans, poses, list(scans), lm, map_shift, merged=self._merged[1]
        )
        if lm.rerender_noise and draw > 0:
            scan = self.rendered(frame, draw)
            reduced = voxel_down_sample(scan, lm.scan_voxel_m, scan_shift)
        elif scan_shift is not None:
            reduced = voxel_down_sample(scan, lm.scan_voxel_m, scan_shift)
        else:
            # The reduced scan is the same for every map draw of the frame: reduced once.
            if self._reduced is None or self._reduced[0] != frame:
                self._reduced = (frame, voxel_down_sample(scan, lm.scan_voxel_m))
            reduced = self._reduced[1]
        if len(reduced) < MIN_SCAN_POINTS:
            raise DataError(
                f"reference scan has {len(reduced)} points after the {lm.scan_voxel_m} m voxel "
                f"reduction ({len(scan)} before); ICP needs at least {MIN_SCAN_POINTS}",
                self.paths.get(frame),
                frame,
            )
        return ScanProblem(IcpProblem(reduced, lmap.points, lmap.normals), lmap, len(scan))
