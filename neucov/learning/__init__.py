"""Learning the covariance: data, loop, MLflow tracking, pre-training, evaluation, prediction.

Entry points (the CLI commands `neucov train`, `neucov pretrain`, `neucov evaluate-model`):
`train_covariance_model`, `pretrain_segmentation`, `evaluate_model`; the Kalman stage uses
`CovariancePredictor`.

The entry points load on first use (PEP 562): neucov.config imports neucov.learning.settings,
which must not pull torch and the training modules (they import neucov.config themselves).
"""

from importlib import import_module
from typing import Any

_EXPORTS = {
    "TrainingRun": "neucov.learning.fit",
    "train_covariance_model": "neucov.learning.fit",
    "CovariancePredictor": "neucov.learning.predictor",
    "PretrainRun": "neucov.learning.pretrain",
    "pretrain_segmentation": "neucov.learning.pretrain",
    "Evaluation": "neucov.learning.scoring",
    "Table2Row": "neucov.learning.scoring",
    "evaluate_model": "neucov.learning.scoring",
}


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'neucov.learning' has no attribute {name!r}")
    value = getattr(import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


__all__ = [
    "CovariancePredictor",
    "Evaluation",
    "PretrainRun",
    "Table2Row",
    "TrainingRun",
    "evaluate_model",
    "pretrain_segmentation",
    "train_covariance_model",
]
