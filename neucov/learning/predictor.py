"""A trained covariance model as the later stages use it: raw scans in, covariances out.

`ScanCovarianceModel` is what Table 2 takes (the edge, `neucov.flows.tracking`, loads one from
MLflow); `SequencePredictor` adapts it to the Kalman stage's `CovariancePredictor` protocol,
reading each frame's scan through the dataset's readers.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

#: Raw scans: [(points (N, 3) LiDAR frame [m], reflectance (N,) or None), ...].
RawScans = list[tuple[np.ndarray, np.ndarray | None]]


@dataclass(frozen=True)
class ScanCovarianceModel:
    """``predict(raw scans)`` -> (B, 6, 6) Y_hat [m^2, rad^2], twist order [u; omega].

    ``uri`` names the model (a tracking URI or a file); ``regime`` is the start-distribution
    regime it was trained under (None when not recorded); stages refuse a model of another
    regime. ``closed_form_input`` ("hessian" for a hybrid, None for scan-only): a hybrid's
    ``predict(scans, closed_forms)`` takes each scan's (6, 6) closed form at its ICP result.
    ``calibration_scale``: the factor fitted on validation drives (1: none); the Kalman stage's
    "predicted" strategy applies it. ``untrained``: the same model as initialised (None when
    its weights file has no initial state). ``settings``: what its model.json records (the
    "icp" and "local_map" settings the closed form was computed with in training), None when
    unknown.
    """

    uri: str
    regime: str | None
    predict: Callable[..., np.ndarray]
    closed_form_input: str | None = None
    calibration_scale: float = 1.0
    untrained: ScanCovarianceModel | None = None
    settings: dict | None = None
    #: A map-aware model: ``predict(scans, closed_forms, maps=[MapInput, ...])``.
    map_features: bool = False


class SequencePredictor:
    """``predict(sequence, frames)`` -> (F, 6, 6) Y_hat of each frame's scan, in their order.

    Parameters
    ----------
    model : the loaded model.
    reader_for : sequence -> SequenceReader of the scans.
    batch_size : scans per call of the model.
    """

    def __init__(
        self,
        model: ScanCovarianceModel,
        reader_for: Callable[[str], object],
        batch_size: int = 16,
    ):
        self.model, self.batch_size = model, batch_size
        self.model_uri, self.regime = model.uri, model.regime
        self.closed_form_input = model.closed_form_input
        self.calibration_scale = model.calibration_scale
        self.map_features = model.map_features
        self._reader_for = reader_for
        self._readers: dict[str, object] = {}
        self.untrained = (
            None
            if model.untrained is None
            else SequencePredictor(model.untrained, reader_for, batch_size)
        )

    def _reader(self, sequence: str):
        if sequence not in self._readers:
            self._readers[sequence] = self._reader_for(sequence)
        return self._readers[sequence]

    def predict_at(
        self, sequence: str, frame: int, closed_form: np.ndarray, map_input=None
    ) -> np.ndarray:
        """(6, 6) a hybrid's covariance of one frame's scan, given the closed form at the ICP
        result the filter just got for it (what a deployed system has); a map-aware model also
        takes ``map_input`` (`neucov.learning.map_features.MapInput`: the filter's prior map
        and that ICP result)."""
        s = self._reader(sequence).scan(int(frame))
        C = np.asarray(closed_form, dtype=np.float64).reshape(1, 6, 6)
        if self.map_features:
            if map_input is None:
                from neucov.errors import DataError

                raise DataError(f"model {self.model_uri} is map-aware: it needs the prior map")
            C = C if self.closed_form_input is not None else None
            return self.model.predict([(s.points_velo, s.reflectance)], C, maps=[map_input])[0]
        return self.model.predict([(s.points_velo, s.reflectance)], C)[0]

    def predict(self, sequence: str, frames: Sequence[int]) -> np.ndarray:
        if self.map_features:
            from neucov.errors import DataError

            raise DataError(
                f"model {self.model_uri} is map-aware: it predicts at each ICP result against "
                "the prior map (predict_at), not from the scans alone"
            )
        if self.closed_form_input is not None:
            from neucov.errors import DataError

            raise DataError(
                f"model {self.model_uri} is a hybrid: it predicts at each ICP result "
                "(predict_at), not from the scans alone"
            )
        reader = self._reader(sequence)
        out = []
        for start in range(0, len(frames), self.batch_size):
            scans = [
                (s.points_velo, s.reflectance)
                for s in (reader.scan(int(f)) for f in frames[start : start + self.batch_size])
            ]
            out.append(self.model.predict(scans))
        return np.concatenate(out) if out else np.zeros((0, 6, 6))


def parse_closed_forms(cells) -> np.ndarray:
    """(B, 6, 6) closed forms from column cells of 36 doubles (row-major); DataError naming
    the row that is not 36 finite numbers."""
    from neucov.errors import DataError

    out = []
    for i, cell in enumerate(cells):
        C = np.asarray(cell, dtype=np.float64).reshape(-1)
        if C.size != 36 or not np.all(np.isfinite(C)):
            raise DataError(f"model input row {i}: closed_form must be 36 finite doubles")
        out.append(C.reshape(6, 6))
    return np.stack(out) if out else np.zeros((0, 6, 6))


def parse_scans(points_cells, reflectance_cells=None) -> RawScans:
    """Raw scans from column cells: each points cell a flat (3N,) or (N, 3) array of doubles,
    each reflectance cell N doubles (zeros when absent or of another length).

    Raises DataError naming the row whose coordinates are not N x 3."""
    from neucov.errors import DataError

    scans: RawScans = []
    for i, cell in enumerate(points_cells):
        points = np.asarray(cell, dtype=np.float64).reshape(-1)
        if points.size % 3:
            raise DataError(f"model input row {i}: {points.size} coordinates, not N x 3")
        points = points.reshape(-1, 3)
        refl = None if reflectance_cells is None else reflectance_cells[i]
        refl = (
            np.zeros(len(points))
            if refl is None or np.size(refl) != len(points)
            else np.asarray(refl, dtype=np.float64)
        )
        scans.append((points, refl))
    return scans


class WeightsModel:
    """A network read without running any code: ``predict(raw scans)`` -> (B, 6, 6), each scan
    reduced exactly as in training, in batches of ``batch_size`` on the CPU.

    ``path`` : a model folder (or its artifacts folder) holding model.json and weights.pt
    (`neucov.learning.model_files`), or a self-describing weights.pt (spec, state_dict, preparer).
    """

    def __init__(self, path, batch_size: int = 8, source: str | None = None):
        from pathlib import Path

        from neucov.learning.model_files import MODEL_JSON, load_model_folder

        path = Path(path)
        if path.is_dir() or path.name == MODEL_JSON:
            loaded = load_model_folder(path, source)
            self.model, self.preparer = loaded.model, loaded.preparer
            self.description = loaded.description
        else:
            from neucov.learning.checkpoint import load_weights

            self.model, self.preparer = load_weights(path)
            self.description = {}
        self.batch_size = batch_size
        self.calibration = (self.model.calibration or {}).get("trained")
        self.has_initial_state = self.model.initial_state is not None

    @property
    def calibration_scale(self) -> float:
        """The validation calibration's scale of this state (1 when the file has none)."""
        return 1.0 if self.calibration is None else float(self.calibration["scale"])

    def initial(self) -> WeightsModel | None:
        """The same model as initialised (its weights file's initial state), or None when the
        file holds none. Built in memory: the folder may be gone by then."""
        if not self.has_initial_state:
            return None
        import copy

        other = copy.copy(self)
        other.model = copy.deepcopy(self.model)
        other.model.load_state_dict(self.model.initial_state)
        other.model.eval()
        other.calibration = (self.model.calibration or {}).get("initial")
        other.has_initial_state = False
        return other

    @property
    def closed_form_input(self) -> str | None:
        return self.model.closed_form_input

    @property
    def settings(self) -> dict:
        """The settings model.json records (ICP and local map of a hybrid's closed form)."""
        return dict(self.description.get("settings") or {})

    @property
    def map_features(self) -> bool:
        return self.model.map_features

    def predict(
        self, scans: RawScans, closed_forms: np.ndarray | None = None, maps=None
    ) -> np.ndarray:
        """``maps`` [MapInput, ...] (`neucov.learning.map_features`): one per scan, for a
        map-aware model (the prior map and the ICP result its features are taken at)."""
        from neucov.learning.inference import predict_covariances

        if self.closed_form_input is not None and closed_forms is None:
            from neucov.errors import DataError

            raise DataError(
                "this covariance model is a hybrid: it needs each scan's closed_form (the "
                f"{self.closed_form_input} closed form at its ICP result; neucov.predict computes "
                "it from a scan and a map)"
            )
        if maps is not None:
            prepared = [
                self.preparer.with_map(p, r, m.prior, m.T_map_scan, m.max_correspondence_m)
                for (p, r), m in zip(scans, maps, strict=True)
            ]
            return predict_covariances(self.model, prepared, self.batch_size, closed_forms)
        prepared = [self.preparer(p, r) for p, r in scans]
        return predict_covariances(self.model, prepared, self.batch_size, closed_forms)


def scan_model_from_folder(
    folder, uri: str | None = None, regime: str | None = None, batch_size: int = 8
) -> ScanCovarianceModel:
    """The model of a (downloaded) model folder as the stages take it, read from its
    model.json and weights.pt only (nothing the folder ships is run; see
    `neucov.learning.model_files.load_model_folder`). ``regime`` defaults to the one model.json
    records."""
    weights = WeightsModel(folder, batch_size, uri)
    regime = regime or weights.settings.get("regime")
    return ScanCovarianceModel(
        uri or str(folder),
        regime,
        weights.predict,
        weights.closed_form_input,
        weights.calibration_scale,
        untrained_model(weights, uri or str(folder), regime),
        weights.settings,
        weights.map_features,
    )


def untrained_model(weights, uri: str, regime: str | None) -> ScanCovarianceModel | None:
    """A logged model as initialised (the "untrained" row), from its WeightsModel; None when
    its weights hold no initial state. A trusted pyfunc's ``weights`` come from the neucov copy
    logged with the model, so the method is looked up, not the class checked."""
    initial_of = getattr(weights, "initial", None)
    initial = initial_of() if initial_of is not None else None
    if initial is None:
        return None
    return ScanCovarianceModel(
        f"{uri} (as initialised)",
        regime,
        initial.predict,
        initial.closed_form_input,
        initial.calibration_scale,
        settings=initial.settings,
        map_features=initial.map_features,
    )
