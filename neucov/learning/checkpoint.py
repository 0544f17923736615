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
    """The RNG states as tensors and plain containers, so `torch.load(weights_only=True)` reads
    them (a numpy array would need the unpickler to run numpy's reconstructors)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": [name, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, cached],
        "python": random.getstate(),
    }


def restore_rng_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    if states.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])
    name, keys, pos, has_gauss, cached = states["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    random.setstate(tuple(states["python"]))


def safe_load(path: Path, what: str = "checkpoint") -> Any:
    """`torch.load` with weights_only=True: tensors and plain containers only, never code.

    A file that names a Python global to call (a pickled class, a crafted payload) is refused
    with a DataError that names the file and the global; an unreadable file is a DataError too.
    """
    import pickle
    import re

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        if found:
            raise DataError(
                f"refused to load this {what}: it asks to call {found.group(1)}, and loading "
                "it could run code (only tensors and plain containers are read, "
                "weights_only=True)",
                path=path,
            ) from None
        raise DataError(
            f"cannot read the {what}: not a torch file ({exc.__class__.__name__})", path=path
        ) from None
    except Exception as exc:  # torch raises several types for a corrupt file
        raise DataError(f"cannot read the {what}: {type(exc).__name__}: {exc}", path=path) from exc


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
    blob = safe_load(path)
    if not isinstance(blob, dict) or "model" not in blob:
        raise DataError("not a neucov training checkpoint (no 'model' state)", path=path)
    return blob


#: The artifact name of a logged model's weights file.
WEIGHTS = "weights"


def save_weights(model, preparer, path: Path) -> Path:
    """weights.pt: network spec, CPU state dict and the scan preparation (a `ScanPreparer`);
    with them, when training set them on the model, its validation calibration
    (``calibration``) and its state as initialised (``initial_state_dict``)."""
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    blob = {
        "spec": model.spec(),
        "state_dict": state,
        "preparer": {"scan_voxel_m": preparer.scan_voxel_m, "n_points": preparer.n_points},
    }
    if getattr(model, "calibration", None) is not None:
        blob["calibration"] = model.calibration
    if getattr(model, "initial_state", None) is not None:
        blob["initial_state_dict"] = {k: v.detach().cpu() for k, v in model.initial_state.items()}
    torch.save(blob, path)
    return path


def load_weights(path: Path):
    """(CovarianceNet in eval mode, ScanPreparer) from a weights.pt; the model's
    ``calibration`` and ``initial_state`` are the file's (None when it has none)."""
    from neucov.learning.data import ScanPreparer
    from neucov.learning.model import model_from_spec

    blob = safe_load(path, "model weights file")
    if not isinstance(blob, dict) or not {"spec", "state_dict", "preparer"} <= set(blob):
        raise DataError("not a neucov weights file (spec, state_dict, preparer)", path=path)
    model = model_from_spec(blob["spec"])
    model.load_state_dict(blob["state_dict"])
    model.eval()
    model.calibration = blob.get("calibration")
    model.initial_state = blob.get("initial_state_dict")
    return model, ScanPreparer(**blob["preparer"])
