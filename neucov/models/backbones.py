"""The backbone registry: every covariance backbone by name, with what the rest of neucov needs
to know about it. A new backbone is one entry here (and its name in `ModelConfig.backbone`).

Sizes, one setting apart (``model.size``):

    cylinder3d  paper  the official cylinder_asym (w = 32, grid 480 x 360 x 32)
                small  `Cylinder3DConfig.small()` (w = 8, grid 120 x 90 x 16)
                tiny   w = 4, grid 60 x 45 x 8 (tests)
    pointnet2   paper  SSG levels of 1024 / 256 / 64 centres, global MLP to 1024
                small  256 / 64 / 16 centres, global MLP to 256
                tiny   64 / 16 centres, global MLP to 64
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from neucov.models.cylinder3d import Cylinder3D, Cylinder3DConfig
from neucov.models.cylinder_partition import CylinderGrid, collate_scans
from neucov.models.pointnet2 import PointNet2, PointNet2Config

Scans = Sequence[tuple[Tensor, Tensor]]


@dataclass(frozen=True)
class Backbone:
    """One backbone.

    name : the ``model.backbone`` value; label : its name in tables (the paper's Table 2).
    network : the torch module, built from its dataclass config.
    config : (size, covariance_from) -> the network's config of a named size.
    config_from_json : the inverse of ``dataclasses.asdict`` of that config (a logged model).
    chol : (network, scans, closed_form=None) -> (B, 6, 6) Cholesky factors of the predicted
        covariances (``closed_form`` (B, 6, 6) for a hybrid network, None otherwise).
    fixed_points : every scan must have the same point count (``model.n_points``).
    segmentation : the network has a segmentation head (pre-training on labels).
    paper_kl, paper_kl_pretrained : the paper's Table 2 KL (None: not in the paper).
    """

    name: str
    label: str
    network: type[nn.Module]
    config: Callable[[str, str], Any]
    config_from_json: Callable[[dict[str, Any]], Any]
    chol: Callable[..., Tensor]
    fixed_points: bool
    segmentation: bool
    paper_kl: float | None = None
    paper_kl_pretrained: float | None = None


def _cylinder_config(size: str, covariance_from: str) -> Cylinder3DConfig:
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


def _cylinder_from_json(values: dict[str, Any]) -> Cylinder3DConfig:
    values = dict(values)
    grid = CylinderGrid(**{k: tuple(v) for k, v in values.pop("grid").items()})
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return Cylinder3DConfig(grid=grid, **values)


def _cylinder_chol(net: nn.Module, scans: Scans, closed_form: Tensor | None = None) -> Tensor:
    points, refl, batch = collate_scans(scans)
    return net(points, refl, batch, len(scans), segmentation=False, closed_form=closed_form).chol


def _pointnet2_config(size: str, covariance_from: str) -> PointNet2Config:
    # PointNet++ pools its last level whatever covariance_from says.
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


def _pointnet2_from_json(values: dict[str, Any]) -> PointNet2Config:
    return PointNet2Config(
        **{
            k: tuple(tuple(x) if isinstance(x, list) else x for x in v)
            if isinstance(v, list)
            else v
            for k, v in values.items()
        }
    )


def _pointnet2_chol(net: nn.Module, scans: Scans, closed_form: Tensor | None = None) -> Tensor:
    points = torch.stack([p for p, _ in scans])
    refl = torch.stack([r.reshape(len(r), -1) for _, r in scans])
    return net(points, refl, closed_form).chol


#: In the paper's Table 2 order.
BACKBONES: dict[str, Backbone] = {
    b.name: b
    for b in (
        Backbone(
            "pointnet2", "PointNet++", PointNet2, _pointnet2_config, _pointnet2_from_json,
            _pointnet2_chol, fixed_points=True, segmentation=False, paper_kl=7.435,
        ),
        Backbone(
            "cylinder3d", "Cylinder3D", Cylinder3D, _cylinder_config, _cylinder_from_json,
            _cylinder_chol, fixed_points=False, segmentation=True, paper_kl=6.612,
            paper_kl_pretrained=6.173,
        ),
    )
}  # fmt: skip


def backbone(name: str) -> Backbone:
    """The registered backbone ``name``; ValueError naming the known ones otherwise."""
    try:
        return BACKBONES[name]
    except KeyError:
        raise ValueError(
            f"unknown backbone {name!r}; expected one of {sorted(BACKBONES)}"
        ) from None
