"""A logged covariance model's plain files, and reading them without running any of its code.

neucov writes two files beside the MLflow pyfunc flavour of every model it logs:

    model.json   what the network is: the backbone and its dataclass config, the scan
                 preparation, the variant ("scan" or "hybrid"), the closed form a hybrid takes
                 and the ICP / local-map settings it was computed with
    weights.pt   the state dict: tensors only, read with torch.load(weights_only=True); the
                 network's state as initialised rides along under the key prefix ``initial/``
                 (the "untrained" row of Tables 2 and 3), its validation calibration in model.json

`load_model_folder` builds the network from neucov's own code (`model_from_spec`) and these two
files (or, in a folder without model.json, from a weights.pt that holds its own spec, read the
same way). It never imports, unpickles or executes anything the folder ships: a folder without
model.json (a pickled ``python_model.pkl``, a models-from-code file, a pickled torch model) is
refused with an `UntrustedModelError` naming the file and what it is. Running a folder's code is
the edge's decision (``--trust-model-code``, or a registry the catalog names as trusted).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from neucov.errors import DataError

MODEL_JSON = "model.json"
WEIGHTS_PT = "weights.pt"
FORMAT = "neucov-covariance-model"
FORMAT_VERSION = 1
#: The pyfunc artifact keys of the two files (MLmodel: flavors.python_function.artifacts).
ARTIFACT_KEYS = {"model_json": MODEL_JSON, "weights": WEIGHTS_PT}
#: The key prefix of the initial state's tensors in weights.pt.
INITIAL_PREFIX = "initial/"
TRUST_HINT = (
    "neucov loads no code from a model folder; pass --trust-model-code to run it "
    "(or name its registry in the catalog's covariance_model.trusted_registries)"
)


class UntrustedModelError(DataError):
    """A model folder that only loads by running code it ships."""


def variant_of(model) -> str:
    """ "hybrid" for a network that takes the Hessian's covariance beside the scan, "regrid" for
    one that takes the shifted grids' (each its own input contract), else "scan"."""
    return variant_name(model.closed_form_input)


def variant_name(closed_form_input: str | None) -> str:
    """The variant of a network taking ``closed_form_input`` (None or "none": scan-only)."""
    return {None: "scan", "none": "scan", "hessian": "hybrid"}.get(
        closed_form_input, str(closed_form_input)
    )


def write_model_files(
    model, preparer, folder: Path, settings: dict[str, Any] | None = None
) -> dict[str, Path]:
    """model.json and weights.pt of ``model`` in ``folder``; returns {artifact key: path}.

    settings : JSON-able extras stored in model.json (e.g. {"icp": ..., "local_map": ...}, the
        settings a hybrid's closed form is computed with; "regime").
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    initial = getattr(model, "initial_state", None) or {}
    state |= {INITIAL_PREFIX + k: v.detach().cpu().contiguous() for k, v in initial.items()}
    torch.save(state, folder / WEIGHTS_PT)
    description = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "variant": variant_of(model),
        "closed_form_input": model.closed_form_input,
        "network": model.spec(),
        "preparer": {"scan_voxel_m": preparer.scan_voxel_m, "n_points": preparer.n_points},
        "weights": WEIGHTS_PT,
        "settings": settings or {},
        "calibration": getattr(model, "calibration", None),
    }
    (folder / MODEL_JSON).write_text(json.dumps(description, indent=1, sort_keys=True) + "\n")
    return {key: folder / name for key, name in ARTIFACT_KEYS.items()}


@dataclass(frozen=True)
class LoadedModel:
    """A network rebuilt from a model folder's plain files.

    model : CovarianceNet in eval mode; preparer : its ScanPreparer;
    description : model.json as read; folder : where it was read from.
    """

    model: Any
    preparer: Any
    description: dict[str, Any]
    folder: Path

    @property
    def variant(self) -> str:
        return str(self.description.get("variant", variant_of(self.model)))

    @property
    def settings(self) -> dict[str, Any]:
        return dict(self.description.get("settings") or {})


def _mlmodel(folder: Path) -> dict[str, Any]:
    import yaml

    path = folder / "MLmodel"
    if not path.is_file():
        return {}
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise DataError(f"MLmodel is not YAML: {exc}", path=path) from None
    return data if isinstance(data, dict) else {}


def _artifact_path(folder: Path, mlmodel: dict[str, Any], key: str) -> Path:
    """Where the pyfunc flavour put an artifact (``artifacts/<name>`` by default)."""
    pyfunc = (mlmodel.get("flavors") or {}).get("python_function") or {}
    entry = (pyfunc.get("artifacts") or {}).get(key) or {}
    relative = entry.get("path") if isinstance(entry, dict) else None
    for candidate in (relative, f"artifacts/{ARTIFACT_KEYS[key]}", ARTIFACT_KEYS[key]):
        if candidate and (folder / candidate).is_file():
            path = (folder / candidate).resolve()
            if not path.is_relative_to(folder.resolve()):
                raise DataError(f"artifact {key} points outside the model folder", path=path)
            return path
    return folder / (relative or f"artifacts/{ARTIFACT_KEYS[key]}")


def code_in_folder(folder: Path) -> tuple[str, str] | None:
    """(file, what it is) of the first thing in a model folder that only loads by running code:
    the pyfunc's pickled python_model, its models-from-code file or custom loader module, a
    pickled model of another flavour; None when there is none."""
    folder = Path(folder)
    mlmodel = _mlmodel(folder)
    flavors = mlmodel.get("flavors") or {}
    pyfunc = flavors.get("python_function") or {}
    if pyfunc.get("python_model"):
        return str(pyfunc["python_model"]), "a pickled Python object (cloudpickle)"
    if pyfunc.get("model_code_path"):
        name = Path(str(pyfunc["model_code_path"])).name
        return name, "Python code that MLflow runs to build the model (models-from-code)"
    loader = pyfunc.get("loader_module")
    if loader and not str(loader).startswith("mlflow."):
        return str(loader), "a Python loader module shipped with the model"
    for pattern, what in (
        ("**/*.pkl", "a pickled Python object"),
        ("**/*.pickle", "a pickled Python object"),
        ("**/*.py", "Python code"),
        ("**/*.pth", "a pickled torch model"),
    ):
        for path in sorted(folder.glob(pattern)):
            return str(path.relative_to(folder)), what
    return None


def neucov_files(folder: str | Path, source: str | None = None) -> tuple[Path, Path]:
    """(model.json, weights.pt) of a model folder; when there is no model.json, the weights.pt
    must describe itself. Reads nothing but MLmodel (YAML) and file names.

    Raises UntrustedModelError naming the file when the folder has neither but holds code or a
    pickle (``source``, the URI it came from, names the folder), DataError otherwise."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError("no model folder there", path=folder)
    mlmodel = _mlmodel(folder)
    json_path = _artifact_path(folder, mlmodel, "model_json")
    weights = _artifact_path(folder, mlmodel, "weights")
    if json_path.is_file() or weights.is_file():
        return json_path, weights
    found = code_in_folder(folder)
    if found is not None:
        name, what = found
        raise UntrustedModelError(f"{source or folder}: {name}: {what}; {TRUST_HINT}")
    raise DataError(
        f"not a neucov model folder: no {MODEL_JSON} (neucov writes it beside the "
        "pyfunc flavour of every model it logs)",
        path=folder,
    )


def load_model_folder(folder: str | Path, source: str | None = None) -> LoadedModel:
    """The network of a (downloaded) model folder, from its model.json and weights.pt alone;
    ``source`` (the URI it was downloaded from) names it in the messages.

    Raises UntrustedModelError naming the file when the folder has no model.json but holds code
    or a pickle (the one-line message says what it is), DataError when model.json or weights.pt
    is not a neucov model's (a weights file that asks to call a Python global included).
    """
    from neucov.learning.checkpoint import safe_load
    from neucov.learning.data import ScanPreparer
    from neucov.learning.model import model_from_spec

    folder = Path(folder)
    if folder.is_file() and folder.name == MODEL_JSON:
        folder = folder.parent
    json_path, legacy = neucov_files(folder, source)
    if not json_path.is_file():
        return _load_self_describing(legacy, folder)
    try:
        description = json.loads(json_path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot read the model description: {exc}", path=json_path) from None
    if not isinstance(description, dict) or description.get("format") != FORMAT:
        raise DataError(f"not a {FORMAT} description", path=json_path)
    if int(description.get("format_version", 0)) > FORMAT_VERSION:
        raise DataError(
            f"format_version {description.get('format_version')} is newer than this neucov "
            f"reads ({FORMAT_VERSION})",
            path=json_path,
        )
    weights_path = legacy
    state = safe_load(weights_path, "model weights file")
    if not (
        isinstance(state, dict)
        and state
        and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items())
    ):
        raise DataError("not a state dict of tensors", path=weights_path)
    initial = {
        k[len(INITIAL_PREFIX) :]: v for k, v in state.items() if k.startswith(INITIAL_PREFIX)
    }
    state = {k: v for k, v in state.items() if not k.startswith(INITIAL_PREFIX)}
    try:
        model = model_from_spec(description["network"])
        model.load_state_dict(state)
        if initial:
            model_from_spec(description["network"]).load_state_dict(initial)  # it fits the net
        preparer = ScanPreparer(**description["preparer"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise DataError(
            f"the weights do not fit the network model.json describes: {exc}", path=weights_path
        ) from None
    model.eval()
    model.calibration = description.get("calibration")
    model.initial_state = initial or None
    return LoadedModel(model, preparer, description, folder)


def _load_self_describing(path: Path, folder: Path) -> LoadedModel:
    """A model folder whose only neucov file is a weights.pt holding its own spec, state dict
    and preparer (read with weights_only=True, like every weights file)."""
    from neucov.learning.checkpoint import load_weights

    model, preparer = load_weights(path)
    description = {
        "format": FORMAT,
        "variant": variant_of(model),
        "closed_form_input": model.closed_form_input,
        "network": model.spec(),
        "settings": {},
    }
    return LoadedModel(model, preparer, description, folder)
