"""The covariance model as an MLflow pyfunc, logged as code (models-from-code).

`neucov.flows.tracking.log_covariance_model` logs this file as the model's `python_model` and
the neucov library as its code: loading the model imports neucov from the model's own folder and
runs this file, so nothing is unpickled. This file imports only mlflow and the library (never
`neucov.flows`), so a model loads wherever neucov's library is. Loading a model still runs the
code it ships: load models only from registries you trust (README, "Trust").

Signature (stored with the model):

    input   pandas DataFrame, one row per scan:
              points       array of doubles, the scan's (N, 3) points in the LiDAR frame [m],
                           flattened row-major (an (N, 3) array per cell is accepted too)
              reflectance  optional array of N doubles in [0, 1] (zeros when absent)
              closed_form  a hybrid model's input: 36 doubles, the row-major (6, 6) closed-form
                           covariance at the scan's ICP result [m^2, rad^2] (the point-to-plane
                           Hessian's sigma^2 H^-1); ignored by a scan-only model
    output  (B, 36) float64: row-major 6x6 covariance Y_hat [m^2, rad^2], twist order
            [u; omega] = (x, y, z, roll, pitch, yaw)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from mlflow.models import set_model
from mlflow.pyfunc import PythonModel

from neucov.errors import DataError
from neucov.learning.checkpoint import WEIGHTS
from neucov.learning.predictor import WeightsModel, parse_closed_forms, parse_scans


class CovariancePyfunc(PythonModel):
    """pyfunc wrapper around a weights.pt (`neucov.learning.predictor.WeightsModel`)."""

    batch_size = 8

    def load_context(self, context) -> None:
        self.weights = WeightsModel(Path(context.artifacts[WEIGHTS]), self.batch_size)
        self.model, self.preparer = self.weights.model, self.weights.preparer

    def predict(self, context, model_input: pd.DataFrame, params: dict[str, Any] | None = None):
        if isinstance(model_input, dict):
            model_input = pd.DataFrame(model_input)
        if "points" not in model_input:
            raise DataError(f"model input needs a 'points' column, got {list(model_input)}")
        refl = list(model_input["reflectance"]) if "reflectance" in model_input else None
        scans = parse_scans(list(model_input["points"]), refl)
        closed_forms = None
        if self.weights.closed_form_input is not None:
            if "closed_form" not in model_input:
                raise DataError(
                    "this covariance model is a hybrid: its input needs a 'closed_form' column "
                    "(36 doubles, the closed form at each scan's ICP result)"
                )
            closed_forms = parse_closed_forms(list(model_input["closed_form"]))
        return self.weights.predict(scans, closed_forms).reshape(len(scans), 36)


set_model(CovariancePyfunc())
