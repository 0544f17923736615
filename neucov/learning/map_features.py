"""Per-point features of a scan against its prior map at the ICP result: what the error of the
registration depends on, and what a scan-only network cannot see.

For each scan point p (scan frame) moved by T_map_scan (the pose ICP returned, never the ground
truth a deployed system lacks), with q its nearest map point and n the map's unit normal at q:

    channel 0  |T p - q|                      distance to the nearest map point [m]
    channel 1  n . (T p - q)                  point-to-plane residual [m]
    channel 2-4  R^T n                        the map normal, rotated into the scan frame
    channel 5  |T p - q| <= max_correspondence_m   inlier flag (1 or 0)

The normal is expressed in the scan frame because the network sees the points in that frame:
the planar augmentation then rotates points and normals alike, and the residual and distances
do not change under it. Distances and residuals are clipped to ``clip_m``: a scan point with no
counterpart in the map (a parked car absent from it) is simply "far", and metres of it would only
swamp the input normalisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from neucov.errors import DataError

#: Channels appended to every scan point (see the module docstring).
N_MAP_FEATURES = 6


@dataclass(frozen=True, eq=False)
class PriorMap:
    """A prior map as the features need it: points (M, 3) and unit normals (M, 3), map frame,
    float64, with its nearest-neighbour search structure built once."""

    points: np.ndarray
    normals: np.ndarray

    def __post_init__(self):
        from scipy.spatial import cKDTree

        pts = np.ascontiguousarray(self.points, dtype=np.float64)
        nrm = np.ascontiguousarray(self.normals, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape or len(pts) == 0:
            raise DataError(
                f"prior map: points {pts.shape} and normals {nrm.shape} must be equal (M, 3), M > 0"
            )
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "normals", nrm)
        object.__setattr__(self, "tree", cKDTree(pts))

    def nearest(self, q_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) int index of the nearest map point of each query (Q, 3) [map frame] and (Q,)
        its distance [m] (exact, a KD-tree)."""
        d, j = self.tree.query(np.asarray(q_map, dtype=np.float64), k=1)
        return np.asarray(j, dtype=np.int64), np.asarray(d, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class MapInput:
    """What a map-aware prediction takes beside the scan: the filter's prior map, the pose its
    ICP just returned (T_map_scan (4, 4), map frame) and the inlier radius [m]."""

    prior: PriorMap
    T_map_scan: np.ndarray
    max_correspondence_m: float


def map_features(
    points_scan: np.ndarray,
    prior: PriorMap,
    T_map_scan: np.ndarray,
    max_correspondence_m: float,
    clip_m: float | None = None,
) -> np.ndarray:
    """(N, 6) float64 map features of scan points (module docstring for the channels).

    Parameters
    ----------
    points_scan : (N, 3) scan points, scan frame [m] (the network's down-sampled input).
    prior : the prior map (map frame).
    T_map_scan : (4, 4) the ICP result: the scan's pose in the map frame.
    max_correspondence_m : the inlier radius (cfg.icp.max_correspondence_m).
    clip_m : distances and |residuals| are clipped to this (default 2 * max_correspondence_m).
    """
    p = np.asarray(points_scan, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(T_map_scan, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise DataError(f"map features: T_map_scan must be a finite (4, 4), got {T.tolist()}")
    clip = 2.0 * max_correspondence_m if clip_m is None else float(clip_m)
    R, t = T[:3, :3], T[:3, 3]
    moved = p @ R.T + t
    j, dist = prior.nearest(moved)
    n = prior.normals[j]
    residual = np.einsum("ij,ij->i", n, moved - prior.points[j])
    out = np.empty((len(p), N_MAP_FEATURES))
    out[:, 0] = np.minimum(dist, clip)
    out[:, 1] = np.clip(residual, -clip, clip)
    out[:, 2:5] = n @ R  # rows R^T n
    out[:, 5] = dist <= max_correspondence_m
    return out


def rotate_map_features(features: np.ndarray, R_new_old: np.ndarray) -> np.ndarray:
    """The features of a scan whose frame is rotated by R_new_old (3, 3) (the planar
    augmentation): the normals turn with the points, distances and residuals stay."""
    out = np.array(features, dtype=np.float64, copy=True)
    out[:, 2:5] = out[:, 2:5] @ np.asarray(R_new_old, dtype=np.float64).T
    return out
