"""Stage 2, learning the covariance: training set, loss, loop, Table 2, prediction.

Entry functions take resolved inputs (a covariance store, scan readers, the run spec) and
return frozen results; nothing here tracks, registers or prints (the edge, `neucov.flows`, does):
`train_model` (with `load_data`), `pretrain_segmentation`, `evaluate_model` (Table 2), and
`SequencePredictor` for the Kalman stage.
"""

from neucov.learning.fit import (
    TrainedModel,
    load_data,
    preparer_for,
    previous_run_id,
    sampling_ess,
    start_sigmas,
    train_model,
    training_key,
    training_plots,
    variant_name,
)
from neucov.learning.inference import choose_device, metrics_dict
from neucov.learning.predictor import ScanCovarianceModel, SequencePredictor
from neucov.learning.pretrain import Pretrained, pretrain_segmentation
from neucov.learning.scoring import Table2, Table2Row, evaluate_model

__all__ = [
    "Pretrained",
    "ScanCovarianceModel",
    "SequencePredictor",
    "Table2",
    "Table2Row",
    "TrainedModel",
    "choose_device",
    "evaluate_model",
    "load_data",
    "metrics_dict",
    "preparer_for",
    "pretrain_segmentation",
    "previous_run_id",
    "sampling_ess",
    "start_sigmas",
    "train_model",
    "training_key",
    "training_plots",
    "variant_name",
]
