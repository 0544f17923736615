"""The covariance model as an MLflow pyfunc, logged as code (models-from-code).

`neucov.flows.tracking.log_covariance_model` logs this file as the model's `python_model` and
the neucov library as its code: loading the model imports neucov from the model's own folder and
runs this file, so nothing is unpickled. This file imports only mlflow and the library (never
`neucov.flows`), so a model loads wherever neucov's library is. Loading the pyfunc runs the code
it ships; neucov's own commands read only the model's model.json and weights.pt unless told to
trust it (README, "Trust").

Signature (stored with the model; one per variant):

    input   pandas DataFrame, one row per scan:
              points       array of doubles, the scan's (N, 3) points in the LiDAR frame [m],
                           flattened row-major (an (N, 3) array per cell is accepted too)
              reflectance  optional array of N doubles in [0, 1] (zeros when absent)
            a hybrid model's input also has:
              closed_form  required: 36 doubles, the row-major (6, 6) closed-form covariance at
                           the scan's ICP result [m^2, rad^2] (the point-to-plane Hessian's
                           sigma^2 H^-1), or an empty array when map_points is given
              map_points   optional: the prior map's points in the world frame [m], flattened
                           (M, 3); with it the model registers the scan against the map and
                           computes its own closed form at the ICP result
              T_world_scan_init  optional: 16 doubles, row-major (4, 4) pose ICP starts from
                           (identity when absent)
    output  (B, 36) float64: row-major 6x6 covariance Y_hat [m^2, rad^2], twist order
            [u; omega] = (x, y, z, roll, pitch, yaw), scan frame

The network itself is read from the model's model.json and weights.pt (tensors only); neucov's
own loader reads those two files without running this one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from mlflow.models import set_model
from mlflow.pyfunc import PythonModel

from neucov.errors import DataError
from neucov.learning.checkpoint import WEIGHTS
from neucov.learning.predictor import WeightsModel, parse_closed_forms, parse_scans


def _empty(cell) -> bool:
    return cell is None or np.size(cell) == 0


class CovariancePyfunc(PythonModel):
    """pyfunc wrapper around the model's model.json + weights.pt
    (`neucov.learning.predictor.WeightsModel`)."""

    batch_size = 8

    def load_context(self, context) -> None:
        source = context.artifacts.get("model_json") or context.artifacts[WEIGHTS]
        self.weights = WeightsModel(Path(source), self.batch_size)
        self.model, self.preparer = self.weights.model, self.weights.preparer

    def _closed_forms(self, model_input: pd.DataFrame, scans) -> np.ndarray:
        """Each row's closed form: given, or computed at the ICP result against map_points."""
        cells = list(model_input["closed_form"]) if "closed_form" in model_input else []
        maps = list(model_input["map_points"]) if "map_points" in model_input else []
        inits = list(model_input["T_world_scan_init"]) if "T_world_scan_init" in model_input else []
        out = []
        for i, (points, _) in enumerate(scans):
            cell = cells[i] if cells else None
            if not _empty(cell):
                out.append(parse_closed_forms([cell])[0])
                continue
            if not maps or _empty(maps[i]):
                raise DataError(
                    f"model input row {i}: this covariance model is a hybrid: it needs "
                    "'closed_form' (36 doubles, the closed form at the scan's ICP result) or "
                    "'map_points' (the prior map, world frame, flattened (M, 3))"
                )
            if self.weights.closed_form_input != "hessian":
                raise DataError(
                    f"model input row {i}: this model takes the "
                    f"{self.weights.closed_form_input!r} covariance at the ICP result, which "
                    "map_points cannot give: pass it as 'closed_form'"
                )
            out.append(self._closed_form_from_map(i, points, maps[i], inits[i] if inits else None))
        return np.stack(out)

    def _closed_form_from_map(self, i: int, points, map_cell, init_cell) -> np.ndarray:
        from neucov.generation.localmap import LocalMapConfig
        from neucov.icp.engine import IcpConfig
        from neucov.predict import predict_covariance

        map_points = np.asarray(map_cell, dtype=np.float64).reshape(-1)
        if map_points.size % 3:
            raise DataError(f"model input row {i}: map_points has {map_points.size} doubles")
        T_init = np.eye(4)
        if not _empty(init_cell):
            T_init = np.asarray(init_cell, dtype=np.float64).reshape(-1)
            if T_init.size != 16:
                raise DataError(f"model input row {i}: T_world_scan_init must be 16 doubles")
            T_init = T_init.reshape(4, 4)
        settings = self.weights.settings
        result = predict_covariance(
            points,
            map_points.reshape(-1, 3),
            T_init,
            icp=IcpConfig(**settings.get("icp", {})),
            local_map=LocalMapConfig(**settings.get("local_map", {})),
        )
        return result.cov_hessian

    def predict(self, context, model_input: pd.DataFrame, params: dict[str, Any] | None = None):
        if isinstance(model_input, dict):
            model_input = pd.DataFrame(model_input)
        if "points" not in model_input:
            raise DataError(f"model input needs a 'points' column, got {list(model_input)}")
        refl = list(model_input["reflectance"]) if "reflectance" in model_input else None
        scans = parse_scans(list(model_input["points"]), refl)
        closed_forms = None
        if self.weights.closed_form_input is not None:
            closed_forms = self._closed_forms(model_input, scans)
        return self.weights.predict(scans, closed_forms).reshape(len(scans), 36)


set_model(CovariancePyfunc())
