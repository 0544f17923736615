"""The covariance model as an MLflow pyfunc: any number of raw scans in, covariances out.

Signature (documented here and stored with the model):

    input   pandas DataFrame, one row per scan:
              points       array of doubles, the scan's (N, 3) points in the LiDAR frame [m],
                           flattened row-major (an (N, 3) array per cell is accepted too)
              reflectance  optional array of N doubles in [0, 1] (zeros when absent)
    output  (B, 36) float64: row-major 6x6 covariance Y_hat [m^2, rad^2], twist order
            [u; omega] = (x, y, z, roll, pitch, yaw)

The wrapper reduces each scan exactly as training did (`ScanPreparer`, stored in weights.pt)
and runs the torch model on the CPU in batches, so a batch of any size works.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from mlflow.pyfunc import PythonModel

from neucov.errors import DataError
from neucov.learning.data import ScanPreparer
from neucov.learning.inference import predict_covariances
from neucov.learning.model import CovarianceNet, model_from_spec

WEIGHTS = "weights"


def save_weights(model: CovarianceNet, preparer: ScanPreparer, path: Path) -> Path:
    """weights.pt: network spec, CPU state dict and the scan preparation."""
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    torch.save(
        {
            "spec": model.spec(),
            "state_dict": state,
            "preparer": {"scan_voxel_m": preparer.scan_voxel_m, "n_points": preparer.n_points},
        },
        path,
    )
    return path


def load_weights(path: Path) -> tuple[CovarianceNet, ScanPreparer]:
    from neucov.learning.checkpoint import safe_load

    blob = safe_load(path, "model weights file")
    if not isinstance(blob, dict) or not {"spec", "state_dict", "preparer"} <= set(blob):
        raise DataError("not a neucov weights file (spec, state_dict, preparer)", path=path)
    model = model_from_spec(blob["spec"])
    model.load_state_dict(blob["state_dict"])
    model.eval()
    return model, ScanPreparer(**blob["preparer"])


def scans_frame(scans: list[tuple[np.ndarray, np.ndarray | None]]) -> pd.DataFrame:
    """The pyfunc input for [(points (N, 3), reflectance (N,) or None), ...]."""
    return pd.DataFrame(
        {
            "points": [np.asarray(p, dtype=np.float64).reshape(-1) for p, _ in scans],
            "reflectance": [
                np.zeros(len(p)) if r is None else np.asarray(r, dtype=np.float64).reshape(-1)
                for p, r in scans
            ],
        }
    )


class CovariancePyfunc(PythonModel):
    """pyfunc wrapper around a `CovarianceNet` (see the module docstring for the signature)."""

    batch_size = 8

    def load_context(self, context) -> None:
        self.model, self.preparer = load_weights(Path(context.artifacts[WEIGHTS]))

    def predict(self, context, model_input: pd.DataFrame, params: dict[str, Any] | None = None):
        if isinstance(model_input, dict):
            model_input = pd.DataFrame(model_input)
        if "points" not in model_input:
            raise DataError(f"model input needs a 'points' column, got {list(model_input)}")
        scans = []
        for i, cell in enumerate(model_input["points"]):
            points = np.asarray(cell, dtype=np.float64).reshape(-1)
            if points.size % 3:
                raise DataError(f"model input row {i}: {points.size} coordinates, not N x 3")
            points = points.reshape(-1, 3)
            refl = None
            if "reflectance" in model_input:
                refl = model_input["reflectance"].iloc[i]
            refl = (
                np.zeros(len(points))
                if refl is None or np.size(refl) != len(points)
                else np.asarray(refl, dtype=np.float64)
            )
            scans.append(self.preparer(points, refl))
        Y = predict_covariances(self.model, scans, self.batch_size)
        return Y.reshape(len(scans), 36)


def signature():
    from mlflow.models import ModelSignature
    from mlflow.types.schema import Array, ColSpec, Schema, TensorSpec

    return ModelSignature(
        inputs=Schema(
            [
                ColSpec(Array("double"), "points"),
                ColSpec(Array("double"), "reflectance", required=False),
            ]
        ),
        outputs=Schema([TensorSpec(np.dtype("float64"), (-1, 36))]),
    )
