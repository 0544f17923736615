"""Training checkpoints: everything a resumed run needs to end where an uninterrupted one would.

``last.pt`` (written every epoch): model and optimiser state, the last finished epoch, the best
validation KL and its epoch, the early-stopping counter, the history, the RNG states (torch,
numpy, python) and the configuration. ``best.pt``: the weights of the best epoch. Both are
written under a temporary name and renamed, so a kill never leaves half a file.
"""

from __future__ import annotations

import os
import random
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import torch

from neucov.errors import DataError

LAST = "last.pt"
BEST = "best.pt"


def rng_states() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def restore_rng_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    if states.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])


def save_atomic(obj: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint dict; DataError naming the file when it cannot be read."""
    path = Path(path)
    if path.is_dir():
        path = path / LAST
    if not path.is_file():
        raise DataError("no checkpoint there", path=path)
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for a corrupt file
        raise DataError(
            f"cannot read the checkpoint: {type(exc).__name__}: {exc}", path=path
        ) from exc
