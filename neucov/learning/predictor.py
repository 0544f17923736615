"""Predicted covariances for the Kalman filter stage, from a model in MLflow."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def model_regime(model_uri: str) -> str | None:
    """The start-distribution regime a logged model was trained under (its run's
    ``neucov.generation.regime`` tag), or None for a model logged before regimes were recorded."""
    import mlflow

    info = mlflow.models.get_model_info(model_uri)
    if not info.run_id:
        return None
    return mlflow.MlflowClient().get_run(info.run_id).data.tags.get("neucov.generation.regime")


class CovariancePredictor:
    """``predict(sequence, frames)`` -> (F, 6, 6) Y_hat [m^2, rad^2], twist order [u; omega],
    the error covariance of an ICP pose of each frame's scan (LiDAR frame).

    Parameters
    ----------
    catalog : where the scans (``dataset``) and the tracking URI come from.
    model_uri : an MLflow model URI; by default ``models:/<covariance_model name>@<alias>``,
        or ``@<alias>-<data_hash>`` (the champion trained on those covariances) with data_hash.
    dataset : catalog dataset of the scans.
    batch_size : scans per forward pass.

    ``regime`` is the start-distribution regime the model was trained under (None when its run
    does not record one); the evaluation refuses a model of another regime.
    """

    def __init__(
        self,
        catalog,
        model_uri: str | None = None,
        dataset: str = "sim",
        batch_size: int = 16,
        data_hash: str | None = None,
    ):
        import mlflow

        from neucov.flows import tracking

        tracking.use_catalog(catalog)
        entry = catalog.entry("covariance_model")
        alias = str(entry.get("alias", "champion"))
        if data_hash:  # the champion among the models trained on these covariances
            alias = tracking.champion_alias(alias, data_hash)
        self.model_uri = model_uri or f"models:/{entry.get('name')}@{alias}"
        self.model = mlflow.pyfunc.load_model(self.model_uri)
        self.regime = model_regime(self.model_uri)
        self.catalog, self.dataset, self.batch_size = catalog, dataset, batch_size
        self._readers: dict[str, object] = {}

    def _reader(self, sequence: str):
        if sequence not in self._readers:
            self._readers[sequence] = self.catalog.open_sequence(self.dataset, sequence)
        return self._readers[sequence]

    def predict(self, sequence: str, frames: Sequence[int]) -> np.ndarray:
        """(F, 6, 6) predicted covariances of the given frames, in their order."""
        from neucov.flows.mlflow_model import scans_frame

        reader = self._reader(sequence)
        out = []
        for start in range(0, len(frames), self.batch_size):
            scans = [
                (s.points_velo, s.reflectance)
                for s in (reader.scan(int(f)) for f in frames[start : start + self.batch_size])
            ]
            out.append(np.asarray(self.model.predict(scans_frame(scans))).reshape(-1, 6, 6))
        return np.concatenate(out) if out else np.zeros((0, 6, 6))
