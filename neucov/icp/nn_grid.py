"""Exact nearest neighbours on a uniform grid whose cells list every map point that can be nearest.

A cell of side ``cell_m`` with centre c and half diagonal h lists the map points p with
|p - c| <= rho_c, rho_c = min(d1_c + 2h + extra_m, r + h + extra_m), where d1_c is the centre's
nearest map distance and r the correspondence radius, sorted by |p - c|. For a query q in the cell
whose nearest point p* lies within r, |p* - c| <= |p* - q| + |q - c| <= min(d1_c + h, r) + h, so
p* is listed; a listed point at |p - c| = s is at least s - |q - c| from q, so a scan in list order
stops as soon as that bound passes the best distance found. The answer is the same point a KD-tree
returns (ties aside), not an approximation. ``extra_m`` widens the lists so that searches also bound
the second-nearest distance, which the native ICP kernel uses to reuse neighbours exactly.

Frames: everything is in the map frame. Stored distances are float32 rounded down, so every bound
derived from them stays a valid lower bound.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from neucov.errors import NeucovError

DEFAULT_CELL_M = 0.5
DEFAULT_EXTRA_M = 0.25


@dataclass(frozen=True, eq=False)
class NnGrid:
    """The grid of one map for one correspondence radius.

    origin : (3,) float64, map frame, corner of cell (0, 0, 0).
    cell_m : cell side, metres.
    dims : (3,) int, cells along x, y, z (multiples of 8); flat indices as in ``cell_index``.
    radius_m : correspondence radius the lists were built for.
    start : (ncells + 1,) int32, cell c lists entries start[c] .. start[c + 1] - 1.
    cand : (ncand,) int32, map point index of each entry.
    dc : (ncand,) float32, distance of the entry's point from the cell centre, rounded down.
    rho : (ncells,) float32, points not listed in a cell are farther than this from its centre.
    map_points, map_normals : (M, 3) float64, C-contiguous.
    """

    origin: np.ndarray
    cell_m: float
    dims: np.ndarray
    radius_m: float
    start: np.ndarray
    cand: np.ndarray
    dc: np.ndarray
    rho: np.ndarray
    map_points: np.ndarray
    map_normals: np.ndarray

    @property
    def n_candidates(self) -> int:
        """Total number of list entries (memory is about 8 bytes each)."""
        return int(self.cand.shape[0])

    @cached_property
    def native_struct(self):
        """The kernel's NcgGrid view of these arrays (valid while this object lives)."""
        from neucov.icp._native.build import NcgGrid

        s = NcgGrid()
        s.origin[:] = self.origin.tolist()
        s.cell = self.cell_m
        s.dims[:] = [int(d) for d in self.dims]
        s.start, s.rho = self.start.ctypes.data, self.rho.ctypes.data
        s.entries = self._entries.ctypes.data
        s.records = self._records.ctypes.data
        s.lo[:] = self.map_points.min(axis=0).tolist()
        s.hi[:] = self.map_points.max(axis=0).tolist()
        return s

    @cached_property
    def _entries(self) -> np.ndarray:
        # The kernel reads (index, distance) pairs interleaved: one cache line per few entries.
        e = np.empty((self.n_candidates, 2), dtype=np.int32)
        e[:, 0] = self.cand
        e[:, 1] = self.dc.view(np.int32)
        return e

    @cached_property
    def _records(self) -> np.ndarray:
        # One 64-byte-aligned cache line per map point: x, y, z, nx, ny, nz, 0, 0.
        raw = np.zeros(8 * len(self.map_points) + 8)
        off = (-raw.ctypes.data % 64) // 8
        rec = raw[off : off + 8 * len(self.map_points)].reshape(-1, 8)
        rec[:, :3], rec[:, 3:6] = self.map_points, self.map_normals
        return rec

    def to_torch(self, device: str | torch.device) -> TorchGrid:
        """The arrays as tensors on ``device`` for the batched torch query."""
        return TorchGrid(self, torch.device(device))


def cell_index(ijk, dims):
    """Flat index of cells (..., 3) int64: 8 x 8 x 8 blocks in row-major order, row-major inside.

    Works on numpy arrays and torch tensors alike; the native kernel computes the same index.
    """
    i, j, k = ijk[..., 0], ijk[..., 1], ijk[..., 2]
    block = ((i >> 3) * (dims[1] >> 3) + (j >> 3)) * (dims[2] >> 3) + (k >> 3)
    return (block << 9) | ((i & 7) << 6) | ((j & 7) << 3) | (k & 7)


def _layout(
    map_points: np.ndarray, cell_m: float, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = map_points.min(axis=0), map_points.max(axis=0)
    pad = radius_m + cell_m
    origin = lo - pad
    dims = (np.ceil((hi - lo + 2 * pad) / cell_m) + 1).astype(np.int64)
    return origin, (dims + 7) // 8 * 8


def _round_down(d: np.ndarray) -> np.ndarray:
    f = d.astype(np.float32)
    over = f.astype(np.float64) > d
    f[over] = np.nextafter(f[over], np.float32(-np.inf))
    return f


def build_grid(
    map_points: np.ndarray,
    map_normals: np.ndarray,
    radius_m: float,
    cell_m: float = DEFAULT_CELL_M,
    extra_m: float = DEFAULT_EXTRA_M,
    backend: str = "auto",
) -> NnGrid:
    """Build the grid of a map.

    Parameters
    ----------
    map_points, map_normals : (M, 3) float64, map frame.
    radius_m : correspondence radius (queries farther than this from every map point get none).
    cell_m : cell side, metres.
    extra_m : widening of each cell's list, metres (longer lists, better reuse bounds).
    backend : "native" (C++ kernel), "numpy", or "auto" (native when it compiles).
    """
    pts = np.ascontiguousarray(map_points, dtype=np.float64)
    nrm = np.ascontiguousarray(map_normals, dtype=np.float64)
    if len(pts) == 0:
        raise NeucovError("build_grid: the map has no points")
    if backend in ("auto", "native"):
        from neucov.icp._native.build import NativeBuildError, load

        try:
            lib = load()
        except NativeBuildError:
            if backend == "native":
                raise
        else:
            return _build_native(lib, pts, nrm, radius_m, cell_m, extra_m)
    if backend not in ("auto", "numpy"):
        raise NeucovError(f"build_grid: unknown backend {backend!r} (native, numpy, auto)")
    return _build_numpy(pts, nrm, radius_m, cell_m, extra_m)


def _build_native(lib, pts, nrm, radius_m, cell_m, extra_m) -> NnGrid:
    dims = np.zeros(3, dtype=np.int32)
    origin = np.zeros(3, dtype=np.float64)
    ncand = ctypes.c_int64(0)
    handle = lib.ncg_grid_build(
        pts.ctypes.data, len(pts), cell_m, radius_m, extra_m,
        dims.ctypes.data, origin.ctypes.data, ctypes.byref(ncand),
    )  # fmt: skip
    if not handle:
        raise NeucovError(f"build_grid: more than 2^31 list entries (cell {cell_m} m too small?)")
    try:
        ncells = int(np.prod(dims.astype(np.int64)))
        start = np.empty(ncells + 1, dtype=np.int32)
        cand = np.empty(ncand.value, dtype=np.int32)
        dc = np.empty(ncand.value, dtype=np.float32)
        rho = np.empty(ncells, dtype=np.float32)
        lib.ncg_grid_export(
            handle, start.ctypes.data, cand.ctypes.data, dc.ctypes.data, rho.ctypes.data
        )
    finally:
        lib.ncg_grid_free(handle)
    return NnGrid(origin, cell_m, dims.astype(np.int64), radius_m, start, cand, dc, rho, pts, nrm)


def _build_numpy(pts, nrm, radius_m, cell_m, extra_m, chunk: int = 512) -> NnGrid:
    """Vectorised twin of the native build (same arithmetic, so the same arrays)."""
    origin, dims = _layout(pts, cell_m, radius_m)
    ncells = int(np.prod(dims))
    h = 0.5 * cell_m * np.sqrt(3.0)
    r_max = radius_m + h + extra_m
    reach = int(np.ceil(r_max / cell_m)) + 1
    ax = np.arange(-reach, reach + 1)
    stencil = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    cells, dists, owners = [], [], []
    for s in range(0, len(pts), chunk):
        p = pts[s : s + chunk]
        base = np.floor((p - origin) / cell_m - 0.5).astype(np.int64)
        idx = base[:, None, :] + stencil[None, :, :]
        ok = np.all((idx >= 0) & (idx < dims), axis=-1)
        centre = origin + (idx + 0.5) * cell_m
        d = centre - p[:, None, :]
        d2 = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]
        ok &= d2 <= r_max * r_max
        cells.append(cell_index(idx[ok], dims))
        dists.append(np.sqrt(d2[ok]))
        owners.append(np.broadcast_to(np.arange(s, s + len(p))[:, None], ok.shape)[ok])
    cell = np.concatenate(cells)
    dist = np.concatenate(dists)
    owner = np.concatenate(owners).astype(np.int32)
    d1 = np.full(ncells, np.inf)
    np.minimum.at(d1, cell, dist)
    limit = np.minimum(d1 + 2 * h + extra_m, r_max)
    keep = dist <= limit[cell]
    cell, dist, owner = cell[keep], dist[keep], owner[keep]
    order = np.lexsort((owner, dist, cell))
    cell, dist, owner = cell[order], dist[order], owner[order]
    start = np.zeros(ncells + 1, dtype=np.int64)
    np.cumsum(np.bincount(cell, minlength=ncells), out=start[1:])
    return NnGrid(
        origin, cell_m, dims, radius_m, start.astype(np.int32), owner, _round_down(dist),
        _round_down(limit), pts, nrm,
    )  # fmt: skip


class TorchGrid:
    """An NnGrid's arrays on a torch device, with an exact batched nearest-neighbour query."""

    def __init__(self, grid: NnGrid, device: torch.device):
        self.device = device
        self.radius_m = grid.radius_m
        self.cell_m = grid.cell_m
        self.origin = torch.as_tensor(grid.origin, dtype=torch.float64, device=device)
        self.dims = torch.as_tensor(grid.dims, dtype=torch.int64, device=device)
        self.start = torch.as_tensor(grid.start.astype(np.int64), device=device)
        self.cand = torch.as_tensor(grid.cand.astype(np.int64), device=device)
        self.dc = torch.as_tensor(grid.dc, dtype=torch.float64, device=device)
        self.map_points = torch.as_tensor(grid.map_points, device=device)
        self.map_normals = torch.as_tensor(grid.map_normals, device=device)

    def nearest(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest map point of each query, if closer than the radius.

        q : (Q, 3) float64 on this grid's device, map frame.
        Returns index (Q,) int64 (-1 where no map point is closer than radius_m) and the squared
        distance (Q,) float64 (inf where none).
        """
        f = torch.floor((q - self.origin) * (1.0 / self.cell_m))
        inside = ((f >= 0) & (f < self.dims)).all(dim=1)
        fi = torch.where(inside[:, None], f, torch.zeros_like(f)).to(torch.int64)
        cell = cell_index(fi, self.dims)
        centre = self.origin + (fi + 0.5) * self.cell_m
        dq = torch.linalg.vector_norm(q - centre, dim=1)
        lo, hi = self.start[cell], self.start[cell + 1]
        best = torch.full((len(q),), torch.inf, dtype=torch.float64, device=self.device)
        best_j = torch.full((len(q),), -1, dtype=torch.int64, device=self.device)
        act = torch.nonzero(inside & (hi > lo)).squeeze(1)
        k = 0
        while act.numel():
            pos = lo[act] + k
            act, pos = act[pos < hi[act]], pos[pos < hi[act]]
            lb = self.dc[pos] - dq[act]
            go = ~((lb > 0) & (lb * lb > best[act]))
            act, pos = act[go], pos[go]
            j = self.cand[pos]
            d = q[act] - self.map_points[j]
            d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
            better = d2 < best[act]
            best[act[better]] = d2[better]
            best_j[act[better]] = j[better]
            k += 1
        miss = ~(best < self.radius_m * self.radius_m)
        best_j[miss] = -1
        best[miss] = torch.inf
        return best_j, best
