"""The covariance network chosen by configuration: a registered backbone
(`neucov.models.backbones`) with the Cholesky head, behind one interface that takes a list of
scans.

`build_model` is the only code that reads `ModelConfig`; the network's own dataclass config is
stored beside its weights so a logged model rebuilds without the configuration tree.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from torch import Tensor, nn

from neucov.config import ModelConfig
from neucov.models.backbones import backbone

HEAD_PREFIX = "covariance_head."


class CovarianceNet(nn.Module):
    """A backbone with the covariance head: list of scans -> (B, 6, 6) Cholesky factors.

    ``forward(scans)`` takes [(points (N_b, 3), reflectance (N_b,)), ...] float32 tensors in
    the LiDAR frame [m]; PointNet++ needs every N_b equal (see `neucov.learning.data`). The
    predicted covariance is Y_hat = L L^T in [m^2, rad^2], twist order [u; omega].
    """

    def __init__(self, backbone_name: str, net_config: Any, closed_form: str = "hessian"):
        super().__init__()
        # The closed form a hybrid takes ("hessian" or "regrid"); a scan-only network takes none.
        self.closed_form = closed_form
        self.registered = backbone(backbone_name)
        self.backbone = self.registered.name
        self.net_config = net_config
        self.net: nn.Module = self.registered.network(net_config)
        # Set by training, carried by the weights file (neucov.learning.checkpoint.save_weights):
        # the validation calibration ({"trained": ..., "initial": ...}, neucov.learning.
        # calibration) and the state dict as initialised (the "untrained" strategy's model).
        self.calibration: dict[str, Any] | None = None
        self.initial_state: dict[str, Tensor] | None = None

    @property
    def head(self) -> nn.Module:
        return self.net.covariance_head

    @property
    def closed_form_input(self) -> str | None:
        """The closed form a hybrid network takes beside each scan ("hessian": the point-to-plane
        Hessian's covariance at the ICP result; "regrid": the shifted voxel grids' there), None
        for a scan-only network."""
        return self.closed_form if getattr(self.net_config, "closed_form_input", False) else None

    @property
    def map_features(self) -> bool:
        """Whether each scan point carries its prior-map features at the ICP result
        (`neucov.learning.map_features`) after its reflectance."""
        return bool(getattr(self.net_config, "map_features", False))

    def forward(
        self, scans: Sequence[tuple[Tensor, Tensor]], closed_form: Tensor | None = None
    ) -> Tensor:
        """``closed_form`` (B, 6, 6) [m^2, rad^2] at each scan's ICP result: required by a
        hybrid network, ignored by a scan-only one (its batches may carry it all the same)."""
        if self.closed_form_input is None:
            closed_form = None
        return self.registered.chol(self.net, scans, closed_form)

    def spec(self) -> dict[str, Any]:
        """What rebuilds this network: backbone name and its dataclass config (JSON-able)."""
        spec = {"backbone": self.backbone, "net_config": dataclasses.asdict(self.net_config)}
        if self.closed_form_input not in (None, "hessian"):  # a Hessian hybrid's spec stays
            spec["closed_form"] = self.closed_form_input
        return spec


def build_model(cfg: ModelConfig) -> CovarianceNet:
    """The network the configuration names (untrained; the head's scale is ones)."""
    net_config = backbone(cfg.backbone).config(cfg.size, cfg.covariance_from)
    if cfg.closed_form_input != "none":
        net_config = dataclasses.replace(net_config, closed_form_input=True)
    if cfg.map_features:
        net_config = dataclasses.replace(net_config, map_features=True)
    closed_form = "hessian" if cfg.closed_form_input == "none" else cfg.closed_form_input
    return CovarianceNet(cfg.backbone, net_config, closed_form)


def model_from_spec(spec: dict[str, Any]) -> CovarianceNet:
    """Inverse of `CovarianceNet.spec`."""
    b = backbone(spec["backbone"])
    return CovarianceNet(
        b.name, b.config_from_json(dict(spec["net_config"])), spec.get("closed_form", "hessian")
    )


def backbone_state(state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
    """The entries of a CovarianceNet (or bare Cylinder3D / PointNet2) state dict outside the
    covariance head, keyed as in CovarianceNet."""
    out = {}
    for key, value in state_dict.items():
        key = key if key.startswith("net.") else f"net.{key}"
        if not key.startswith(f"net.{HEAD_PREFIX}"):
            out[key] = value
    return out
