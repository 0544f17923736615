"""Cylinder3D (Zhu et al., CVPR 2021) in plain torch, with a segmentation and a covariance head.

Layout of the official ``cylinder_asym`` (xinge008/Cylinder3D): cylindrical partition and point
encoder (`neucov.models.cylinder_partition`), then the asymmetric sparse U-Net
(`neucov.models.cylinder_blocks`), widths w = ``init_size`` (official 32):

    ResContextBlock(16 -> w)
    ResBlock w -> 2w (stride 2)      ResBlock 2w -> 4w (stride 2)
    ResBlock 4w -> 8w (stride 2,2,1) ResBlock 8w -> 16w (stride 2,2,1)     [bottleneck: 16w]
    UpBlock 16w -> 16w, 16w -> 8w, 8w -> 4w, 4w -> 2w   (each back to its ResBlock's sites)
    DDCM (ReconBlock) 2w -> 2w, concatenated with its input -> 4w            [decoder: 4w]
    segmentation: submanifold 3x3x3 conv 4w -> num_classes (with bias), one logit row per cell

Covariance head: the features of one level are pooled over each scan's active cells, the mean
and the max concatenated, and fed to `CovarianceHead`. The default level is the decoder output
(4w channels at full resolution), the features the segmentation pre-training shapes, so that
pre-training carries over to the covariance; ``covariance_from="bottleneck"`` pools the 16w
coarsest features instead (and then skips the decoder when no segmentation is asked for).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor, nn

from neucov.learning.map_features import N_MAP_FEATURES
from neucov.models.cylinder_blocks import ReconBlock, ResBlock, ResContextBlock, UpBlock
from neucov.models.cylinder_partition import (
    CylinderGrid,
    CylinderPartition,
    PointFeatureNet,
    cylinder_partition,
    scatter_max,
)
from neucov.models.head import DEFAULT_DIAG_FLOOR, covariance_from_cholesky, make_head
from neucov.models.sparse import SparseTensor, SubMConv3d


@dataclass(frozen=True)
class Cylinder3DConfig:
    """Widths and grid; the defaults are the official SemanticKITTI model.

    Attributes
    ----------
    grid : cylindrical volume and cells (480 x 360 x 32 over rho 0-50 m, phi +-pi, z -4..2 m).
    point_hidden, point_pooled : point-MLP widths (64, 128, 256) and pooled width (256).
    backbone_in : width after compression (16).
    init_size : w, the backbone's base width (32).
    num_classes : segmentation classes (20 for SemanticKITTI).
    covariance_from : "decoder" (4w) or "bottleneck" (16w) features for the covariance head.
    head_hidden : Linear-ReLU widths of the covariance head.
    diag_floor : pivot floor of the head's Cholesky parameterisation.
    closed_form_input : the head also takes a closed-form covariance (the hybrid).
    map_features : every point also carries its features against the prior map at the ICP
        result (`neucov.learning.map_features`, 6 channels after the reflectance), appended to
        the point encoder's 9 inputs.
    """

    grid: CylinderGrid = field(default_factory=CylinderGrid)
    point_hidden: tuple[int, ...] = (64, 128, 256)
    point_pooled: int = 256
    backbone_in: int = 16
    init_size: int = 32
    num_classes: int = 20
    covariance_from: Literal["decoder", "bottleneck"] = "decoder"
    head_hidden: tuple[int, ...] = (256, 128)
    diag_floor: float = DEFAULT_DIAG_FLOOR
    closed_form_input: bool = False
    map_features: bool = False

    @classmethod
    def small(cls, **overrides) -> Cylinder3DConfig:
        """A model that trains in minutes on a CPU: w = 8, grid 120 x 90 x 16, narrow MLPs."""
        values = dict(
            grid=CylinderGrid(grid_size=(120, 90, 16)),
            point_hidden=(32, 64, 128),
            point_pooled=128,
            init_size=8,
            head_hidden=(64, 64),
        )
        values.update(overrides)
        return cls(**values)

    @property
    def covariance_features(self) -> int:
        """Width F of one pooling (mean or max) for the covariance head."""
        return (4 if self.covariance_from == "decoder" else 16) * self.init_size


@dataclass(frozen=True, eq=False)
class Cylinder3DOutput:
    """What one forward pass produced; heads that were not asked for are None.

    Attributes
    ----------
    partition : cells of the points (``partition.point_to_voxel`` maps points to logit rows).
    voxel_logits : (V, num_classes) segmentation logits per occupied cell.
    pooled : (B, 2F) mean and max pooled features per scan.
    chol : (B, 6, 6) lower-triangular factor L of the predicted covariance Y_hat = L L^T.
    """

    partition: CylinderPartition
    voxel_logits: Tensor | None
    pooled: Tensor | None
    chol: Tensor | None

    @property
    def point_logits(self) -> Tensor:
        """(P, num_classes) logits of every input point (its cell's)."""
        if self.voxel_logits is None:
            raise ValueError("the segmentation head was not run")
        return self.voxel_logits[self.partition.point_to_voxel]

    @property
    def covariance(self) -> Tensor:
        """(B, 6, 6) float64 Y_hat in [m^2, rad^2], twist order [u; omega]."""
        if self.chol is None:
            raise ValueError("the covariance head was not run")
        return covariance_from_cholesky(self.chol)


def global_pool(x: SparseTensor) -> Tensor:
    """(B, 2C) mean and max of the (N, C) features over each batch element's sites."""
    batch = x.coords[:, 0]
    counts = torch.bincount(batch, minlength=x.batch_size).clamp_min(1).to(x.features)
    sums = x.features.new_zeros((x.batch_size, x.features.shape[1])).index_add(0, batch, x.features)
    return torch.cat((sums / counts[:, None], scatter_max(x.features, batch, x.batch_size)), dim=1)


class Cylinder3D(nn.Module):
    """Cylinder3D backbone with a segmentation head and a covariance head.

    ``forward(points (P, 3), reflectance (P,), batch_index (P,))``: a flat batch of scans in the
    sensor frame (see `neucov.models.cylinder_partition.collate_scans`).
    """

    def __init__(self, config: Cylinder3DConfig | None = None):
        super().__init__()
        self.config = config = config or Cylinder3DConfig()
        w = config.init_size
        self.point_net = PointFeatureNet(
            9 + (N_MAP_FEATURES if config.map_features else 0),
            config.point_hidden,
            config.point_pooled,
            config.backbone_in,
        )
        self.context = ResContextBlock(config.backbone_in, w)
        self.down = nn.ModuleList(
            [
                ResBlock(w, 2 * w, (2, 2, 2), "down2"),
                ResBlock(2 * w, 4 * w, (2, 2, 2), "down3"),
                ResBlock(4 * w, 8 * w, (2, 2, 1), "down4"),
                ResBlock(8 * w, 16 * w, (2, 2, 1), "down5"),
            ]
        )
        self.up = nn.ModuleList(
            [
                UpBlock(16 * w, 16 * w, "down5"),
                UpBlock(16 * w, 8 * w, "down4"),
                UpBlock(8 * w, 4 * w, "down3"),
                UpBlock(4 * w, 2 * w, "down2"),
            ]
        )
        self.recon = ReconBlock(2 * w, 2 * w)
        self.logits = SubMConv3d(4 * w, config.num_classes, 3, bias=True)
        self.covariance_head = make_head(
            2 * config.covariance_features,
            config.head_hidden,
            config.diag_floor,
            config.closed_form_input,
        )

    def encode(
        self,
        points: Tensor,
        reflectance: Tensor,
        batch_index: Tensor,
        batch_size: int | None = None,
    ) -> tuple[SparseTensor, CylinderPartition]:
        """Partition and point encoder: the backbone's input SparseTensor and the partition.

        ``reflectance`` (P,), or (P, 1 + 6) with a map-aware network: the reflectance, then the
        point's map features, which join the 9 partition features of the point encoder."""
        extra = None
        if reflectance.ndim == 2:
            reflectance, extra = reflectance[:, 0], reflectance[:, 1:]
        if (extra is not None) != self.config.map_features or (
            extra is not None and extra.shape[1] != N_MAP_FEATURES
        ):
            got = 0 if extra is None else extra.shape[1]
            want = N_MAP_FEATURES if self.config.map_features else 0
            raise ValueError(f"expected {want} map feature channels per point, got {got}")
        part = cylinder_partition(points, reflectance, batch_index, self.config.grid, batch_size)
        dtype = self.point_net.compression[0].weight.dtype
        point_features = part.point_features.to(dtype)
        if extra is not None:
            point_features = torch.cat((point_features, extra.to(dtype)), dim=1)
        features = self.point_net(point_features, part.point_to_voxel, len(part.voxel_coords))
        x = SparseTensor(features, part.voxel_coords, self.config.grid.grid_size, part.batch_size)
        return x, part

    def forward(
        self,
        points: Tensor,
        reflectance: Tensor,
        batch_index: Tensor,
        batch_size: int | None = None,
        segmentation: bool = True,
        covariance: bool = True,
        closed_form: Tensor | None = None,
    ) -> Cylinder3DOutput:
        """Run the network; ``segmentation`` / ``covariance`` choose the heads. ``closed_form``
        (B, 6, 6): the hybrid head's closed-form covariances (``config.closed_form_input``)."""
        x, part = self.encode(points, reflectance, batch_index, batch_size)
        x = self.context(x)
        skips = []
        for block in self.down:
            x, skip = block(x)
            skips.append(skip)
        bottleneck = x
        decoder = None
        if segmentation or self.config.covariance_from == "decoder":
            for block, skip in zip(self.up, reversed(skips), strict=True):
                x = block(x, skip)
            recon = self.recon(x)
            decoder = x.replace_features(torch.cat((recon.features, x.features), dim=1))
        logits = self.logits(decoder).features if segmentation else None
        pooled = chol = None
        if covariance:
            source = decoder if self.config.covariance_from == "decoder" else bottleneck
            pooled = global_pool(source)
            chol = self.covariance_head(pooled, closed_form)
        return Cylinder3DOutput(part, logits, pooled, chol)
