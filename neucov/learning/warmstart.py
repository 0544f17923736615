"""Start a covariance model from pre-trained backbone weights (``train.init_from``).

The source is a checkpoint path (a training ``last.pt`` / ``best.pt``, a pyfunc ``weights.pt``
or a folder holding one) or an MLflow model URI (``models:/...``, ``runs:/...``) of a model
logged by neucov. Only the backbone is loaded; the covariance head keeps its fresh weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from neucov.errors import DataError
from neucov.learning.checkpoint import safe_load
from neucov.learning.model import HEAD_PREFIX, CovarianceNet, backbone_state


@dataclass(frozen=True)
class WarmStart:
    """Which backbone keys were loaded, which of the model's backbone keys the source lacked,
    and which source keys the model has no place for."""

    source: str
    loaded: tuple[str, ...]
    missing: tuple[str, ...]
    unexpected: tuple[str, ...]


def is_model_uri(source: str) -> bool:
    """Whether ``source`` names a tracked model (``models:/``, ``runs:/`` or another URI) rather
    than a checkpoint file; the edge (neucov.flows.tracking) resolves those."""
    return "://" in source or source.startswith(("models:/", "runs:/"))


def checkpoint_state_dict(source: str | Path) -> dict[str, Tensor]:
    """The state dict a checkpoint path holds (a training ``last.pt`` / ``best.pt``, a
    ``weights.pt`` or a folder holding one)."""
    path = Path(source)
    for candidate in (path, path / "best.pt", path / "weights.pt", path / "last.pt"):
        if candidate.is_file():
            blob = safe_load(candidate, "init_from checkpoint")
            for key in ("state_dict", "model"):
                if isinstance(blob, dict) and key in blob:
                    blob = blob[key]
                    break
            if not (
                isinstance(blob, dict)
                and blob
                and all(isinstance(k, str) and isinstance(v, Tensor) for k, v in blob.items())
            ):
                raise DataError(
                    "init_from: not a neucov checkpoint or weights file (expected a state "
                    f"dict of tensors, found {type(blob).__name__})",
                    path=candidate,
                )
            return blob
    raise DataError("init_from: no checkpoint file there", path=path)


def load_backbone(model: CovarianceNet, state: dict[str, Tensor], source: str) -> WarmStart:
    """Copy the backbone weights of ``state`` (read from ``source``) into ``model`` (the head
    is left alone).

    Raises DataError naming the key when a tensor's shape differs (a different model size).
    """
    incoming = backbone_state(state)
    own = {k: v for k, v in model.state_dict().items() if not k.startswith(f"net.{HEAD_PREFIX}")}
    for key, value in incoming.items():
        if key in own and own[key].shape != value.shape:
            raise DataError(
                f"init_from {source}: {key} has shape {tuple(value.shape)}, the model "
                f"expects {tuple(own[key].shape)} (another model size?)"
            )
    loaded = sorted(k for k in incoming if k in own)
    with torch.no_grad():
        model.load_state_dict({k: incoming[k] for k in loaded}, strict=False)
    return WarmStart(
        source,
        tuple(loaded),
        tuple(sorted(set(own) - set(incoming))),
        tuple(sorted(set(incoming) - set(own))),
    )
