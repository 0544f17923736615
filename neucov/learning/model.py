"""The covariance network chosen by configuration: a backbone (Cylinder3D or PointNet++) with the
Cholesky head, behind one interface that takes a list of scans.

Sizes, one setting apart (``model.size``):

    cylinder3d  paper  the official cylinder_asym (w = 32, grid 480 x 360 x 32)
                small  `Cylinder3DConfig.small()` (w = 8, grid 120 x 90 x 16)
                tiny   w = 4, grid 60 x 45 x 8 (tests)
    pointnet2   paper  SSG levels of 1024 / 256 / 64 centres, global MLP to 1024
                small  256 / 64 / 16 centres, global MLP to 256
                tiny   64 / 16 centres, global MLP to 64

`build_model` is the only code that reads `ModelConfig`; the network's own dataclass config is
stored beside its weights so a logged model rebuilds without the configuration tree.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from neucov.config import ModelConfig
from neucov.models import (
    Cylinder3D,
    Cylinder3DConfig,
    CylinderGrid,
    PointNet2,
    PointNet2Config,
    collate_scans,
)

HEAD_PREFIX = "covariance_head."


def cylinder_config(size: str, covariance_from: str) -> Cylinder3DConfig:
    """Cylinder3D widths of a named size."""
    if size == "paper":
        return Cylinder3DConfig(covariance_from=covariance_from)
    if size == "small":
        return Cylinder3DConfig.small(covariance_from=covariance_from)
    return Cylinder3DConfig.small(
        grid=CylinderGrid(grid_size=(60, 45, 8)),
        point_hidden=(16, 32, 64),
        point_pooled=64,
        init_size=4,
        head_hidden=(32, 32),
        covariance_from=covariance_from,
    )


def pointnet2_config(size: str) -> PointNet2Config:
    """PointNet++ SSG levels of a named size."""
    if size == "paper":
        return PointNet2Config()
    if size == "small":
        return PointNet2Config(
            n_centres=(256, 64, 16),
            radii=(1.0, 3.0, 8.0),
            n_samples=(16, 16, 16),
            widths=((16, 16, 32), (32, 32, 64), (64, 64, 128)),
            global_widths=(128, 256),
            head_hidden=(64, 64),
        )
    return PointNet2Config(
        n_centres=(64, 16),
        radii=(2.0, 8.0),
        n_samples=(8, 8),
        widths=((8, 16), (16, 32)),
        global_widths=(32, 64),
        head_hidden=(32,),
    )


class CovarianceNet(nn.Module):
    """A backbone with the covariance head: list of scans -> (B, 6, 6) Cholesky factors.

    ``forward(scans)`` takes [(points (N_b, 3), reflectance (N_b,)), ...] float32 tensors in
    the LiDAR frame [m]; PointNet++ needs every N_b equal (see `neucov.learning.data`). The
    predicted covariance is Y_hat = L L^T in [m^2, rad^2], twist order [u; omega].
    """

    def __init__(self, backbone: str, net_config: Cylinder3DConfig | PointNet2Config):
        super().__init__()
        self.backbone = backbone
        self.net_config = net_config
        if backbone == "cylinder3d":
            self.net: nn.Module = Cylinder3D(net_config)  # type: ignore[arg-type]
        elif backbone == "pointnet2":
            self.net = PointNet2(net_config)  # type: ignore[arg-type]
        else:
            raise ValueError(f"unknown backbone {backbone!r}; expected cylinder3d or pointnet2")

    @property
    def head(self) -> nn.Module:
        return self.net.covariance_head

    def forward(self, scans: Sequence[tuple[Tensor, Tensor]]) -> Tensor:
        if self.backbone == "cylinder3d":
            points, refl, batch = collate_scans(scans)
            return self.net(points, refl, batch, len(scans), segmentation=False).chol
        points = torch.stack([p for p, _ in scans])
        refl = torch.stack([r.reshape(-1, 1) for _, r in scans])
        return self.net(points, refl).chol

    def spec(self) -> dict[str, Any]:
        """What rebuilds this network: backbone name and its dataclass config (JSON-able)."""
        return {"backbone": self.backbone, "net_config": dataclasses.asdict(self.net_config)}


def build_model(cfg: ModelConfig) -> CovarianceNet:
    """The network the configuration names (untrained; the head's scale is ones)."""
    if cfg.backbone == "cylinder3d":
        return CovarianceNet("cylinder3d", cylinder_config(cfg.size, cfg.covariance_from))
    return CovarianceNet("pointnet2", pointnet2_config(cfg.size))


def model_from_spec(spec: dict[str, Any]) -> CovarianceNet:
    """Inverse of `CovarianceNet.spec`."""
    values = dict(spec["net_config"])
    if spec["backbone"] == "cylinder3d":
        grid = CylinderGrid(**{k: tuple(v) for k, v in values.pop("grid").items()})
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return CovarianceNet("cylinder3d", Cylinder3DConfig(grid=grid, **values))
    values = {
        k: tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
        for k, v in values.items()
    }
    return CovarianceNet("pointnet2", PointNet2Config(**values))


def backbone_state(state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
    """The entries of a CovarianceNet (or bare Cylinder3D / PointNet2) state dict outside the
    covariance head, keyed as in CovarianceNet."""
    out = {}
    for key, value in state_dict.items():
        key = key if key.startswith("net.") else f"net.{key}"
        if not key.startswith(f"net.{HEAD_PREFIX}"):
            out[key] = value
    return out
