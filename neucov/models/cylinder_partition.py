"""Cylindrical partition of LiDAR scans and Cylinder3D's point-wise feature encoder.

Faithful to the official Cylinder3D (xinge008/Cylinder3D, dataloader/dataset_semantickitti.py
``cylinder_dataset`` and network/cylinder_fea_generator.py ``cylinder_fea``):

- points go to (rho, phi, z), rho = |(x, y)|, phi = atan2(y, x); each is clipped to the fixed
  volume [min_bound, max_bound] and binned with ``interval = (max - min) / (grid - 1)``, so
  the clipped maximum falls in the last cell (the official code's choice, kept);
- 9 features per point: offset to its cell centre in (rho, phi, z) (3), rho, phi, z (3), x, y
  (2), reflectance (1);
- a point-wise MLP (BatchNorm, then Linear-BatchNorm-ReLU 64-128-256, then Linear to 256), a max
  over the points of each occupied cell, and a Linear-ReLU compression to the backbone's input
  width (16 in the official configuration).

The official encoder also shuffles the points before pooling; a max does not depend on order,
so that is left out.

Input convention: a batch is flat, points (P, 3) in the sensor frame (metres), reflectance (P,)
and batch_index (P,) int in [0, B); `collate_scans` builds it from a list of scans.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from neucov.models.sparse import keys_to_coords, linear_keys


@dataclass(frozen=True)
class CylinderGrid:
    """The fixed cylindrical volume and its cells (official SemanticKITTI values by default).

    Attributes
    ----------
    grid_size : cells along (rho, phi, z).
    min_bound, max_bound : volume in (rho [m], phi [rad], z [m]); points outside are clipped.
    """

    grid_size: tuple[int, int, int] = (480, 360, 32)
    min_bound: tuple[float, float, float] = (0.0, -math.pi, -4.0)
    max_bound: tuple[float, float, float] = (50.0, math.pi, 2.0)

    def intervals(self) -> tuple[float, float, float]:
        """Cell size per axis, (max - min) / (grid - 1) as in the official code."""
        return tuple(  # type: ignore[return-value]
            (hi - lo) / (n - 1)
            for lo, hi, n in zip(self.min_bound, self.max_bound, self.grid_size, strict=True)
        )


@dataclass(frozen=True, eq=False)
class CylinderPartition:
    """Points of a batch assigned to cylindrical cells.

    Attributes
    ----------
    point_features : (P, 9) float features (see the module docstring), in the points' dtype.
    point_cells : (P, 4) int64 cell [batch, rho_i, phi_j, z_k] of every point.
    voxel_coords : (V, 4) int64 occupied cells, unique, sorted by (batch, i, j, k).
    point_to_voxel : (P,) int64 row of each point's cell in ``voxel_coords``.
    batch_size : B.
    """

    point_features: Tensor
    point_cells: Tensor
    voxel_coords: Tensor
    point_to_voxel: Tensor
    batch_size: int


def collate_scans(scans: Sequence[tuple[Tensor, Tensor]]) -> tuple[Tensor, Tensor, Tensor]:
    """Flatten a list of (points (N_b, 3), reflectance (N_b,)) into (points, reflectance, batch)."""
    points = torch.cat([p for p, _ in scans])
    # (N_b,) reflectance, or (N_b, C) reflectance and map features (a map-aware network)
    reflectance = torch.cat([r if r.ndim == 2 else r.reshape(-1) for _, r in scans])
    batch = torch.cat(
        [
            torch.full((len(p),), b, dtype=torch.int64, device=p.device)
            for b, (p, _) in enumerate(scans)
        ]
    )
    return points, reflectance, batch


def cylinder_partition(
    points: Tensor,
    reflectance: Tensor,
    batch_index: Tensor,
    grid: CylinderGrid,
    batch_size: int | None = None,
) -> CylinderPartition:
    """Cells and 9-D features of a flat batch of points.

    Parameters
    ----------
    points : (P, 3) float x, y, z in the sensor frame [m].
    reflectance : (P,) float remission, as stored by the dataset (KITTI: 0..1).
    batch_index : (P,) int sample of every point, in [0, B).
    grid : the cylindrical volume.
    batch_size : B; by default max(batch_index) + 1.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {tuple(points.shape)}")
    if reflectance.shape != points.shape[:1] or batch_index.shape != points.shape[:1]:
        raise ValueError(
            f"reflectance {tuple(reflectance.shape)} and batch_index {tuple(batch_index.shape)} "
            f"must be ({points.shape[0]},)"
        )
    batch_index = batch_index.long()
    if batch_size is None:
        batch_size = int(batch_index.max()) + 1 if len(batch_index) else 1
    rho = torch.linalg.vector_norm(points[:, :2], dim=1)
    phi = torch.atan2(points[:, 1], points[:, 0])
    polar = torch.stack((rho, phi, points[:, 2]), dim=1)
    lo = polar.new_tensor(grid.min_bound)
    hi = polar.new_tensor(grid.max_bound)
    step = polar.new_tensor(grid.intervals())
    cells = torch.floor((torch.minimum(torch.maximum(polar, lo), hi) - lo) / step).long()
    # float rounding at the clipped maximum can give index grid_size; keep it in the grid
    cells = torch.minimum(cells, torch.tensor(grid.grid_size, device=cells.device) - 1)
    centres = (cells.to(polar.dtype) + 0.5) * step + lo
    features = torch.cat(
        (polar - centres, polar, points[:, :2], reflectance[:, None].to(polar.dtype)), dim=1
    )
    point_cells = torch.cat((batch_index[:, None], cells), dim=1)
    keys, point_to_voxel = torch.unique(
        linear_keys(point_cells, grid.grid_size), return_inverse=True
    )
    voxel_coords = keys_to_coords(keys, grid.grid_size)
    return CylinderPartition(features, point_cells, voxel_coords, point_to_voxel, batch_size)


def scatter_max(values: Tensor, index: Tensor, n: int) -> Tensor:
    """(n, C) row-wise max of (P, C) values grouped by (P,) index; empty groups are 0.

    The maximum is found without autograd, then the winning rows (the first on ties) are
    gathered: the backward pass is a scatter of n * C gradients instead of torch's
    ``scatter_reduce("amax")`` backward over all P * C values (several times faster on the CPU).
    """
    with torch.no_grad():
        expanded = index[:, None].expand_as(values)
        best = values.new_zeros((n, values.shape[1])).scatter_reduce(
            0, expanded, values, reduce="amax", include_self=False
        )
        rows = torch.arange(len(values), device=values.device)[:, None].expand_as(values)
        rows = torch.where(values == best[index], rows, len(values))
        winner = torch.full_like(best, len(values), dtype=torch.int64).scatter_reduce(
            0, expanded, rows, reduce="amin", include_self=True
        )
    empty = winner == len(values)
    picked = torch.gather(values, 0, winner.masked_fill(empty, 0))
    return picked.masked_fill(empty, 0.0)


class PointFeatureNet(nn.Module):
    """Point-wise MLP, max-pool per cell, compression: (P, 9) -> (V, out_channels).

    Parameters
    ----------
    in_channels : point feature width (9).
    hidden : widths of the Linear-BatchNorm-ReLU layers (official 64, 128, 256).
    pooled_channels : width of the last Linear before pooling (official 256).
    out_channels : width after the Linear-ReLU compression (official 16).
    """

    def __init__(
        self,
        in_channels: int = 9,
        hidden: Sequence[int] = (64, 128, 256),
        pooled_channels: int = 256,
        out_channels: int = 16,
    ):
        super().__init__()
        layers: list[nn.Module] = [nn.BatchNorm1d(in_channels)]
        width = in_channels
        for h in hidden:
            layers += [nn.Linear(width, h), nn.BatchNorm1d(h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, pooled_channels))
        self.point_mlp = nn.Sequential(*layers)
        self.compression = nn.Sequential(nn.Linear(pooled_channels, out_channels), nn.ReLU())

    def forward(self, point_features: Tensor, point_to_voxel: Tensor, n_voxels: int) -> Tensor:
        pooled = scatter_max(self.point_mlp(point_features), point_to_voxel, n_voxels)
        return self.compression(pooled)
