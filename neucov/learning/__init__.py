"""Learning the covariance: data, loop, MLflow tracking, pre-training, evaluation, prediction.

Entry points (the CLI commands `neucov train`, `neucov pretrain`, `neucov evaluate-model`):
`train_covariance_model`, `pretrain_segmentation`, `evaluate_model`; the Kalman stage uses
`CovariancePredictor`.
"""

from neucov.learning.fit import TrainingRun, train_covariance_model
from neucov.learning.predictor import CovariancePredictor
from neucov.learning.pretrain import PretrainRun, pretrain_segmentation
from neucov.learning.scoring import Evaluation, Table2Row, evaluate_model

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
