"""Stage 2, learning the covariance: training set, loss, loop, Table 2, prediction.

Entry functions take resolved inputs (a covariance store, scan readers, the run spec) and
return frozen results; nothing here tracks, registers or prints (the edge, `neucov.flows`, does):
`train_model` (with `load_data`), `pretrain_segmentation`, `evaluate_model` (Table 2), and
`SequencePredictor` for the Kalman stage.

The entry points load on first use (PEP 562): neucov.config imports neucov.learning.train_config,
which must not pull torch and the training modules (they import neucov.config themselves).
"""

from neucov.lazy import lazy_exports

_EXPORTS = {
    **dict.fromkeys(
        [
            "TrainedModel",
            "load_data",
            "preparer_for",
            "previous_run_id",
            "start_sigmas",
            "train_model",
            "training_key",
            "training_plots",
            "variant_name",
        ],
        "neucov.learning.fit",
    ),
    "metrics_dict": "neucov.learning.inference",
    # What the filter's map-aware prediction takes (neucov.evaluation.localizer).
    "MapInput": "neucov.learning.map_features",
    "PriorMap": "neucov.learning.map_features",
    "ScanCovarianceModel": "neucov.learning.predictor",
    "SequencePredictor": "neucov.learning.predictor",
    "Pretrained": "neucov.learning.pretrain",
    "pretrain_segmentation": "neucov.learning.pretrain",
    "Table2": "neucov.learning.scoring",
    "Table2Row": "neucov.learning.scoring",
    "evaluate_model": "neucov.learning.scoring",
    # What a report of Table 2 scores with (neucov.evaluation.report_build).
    "CLOSED_FORM_ROWS": "neucov.learning.scoring",
    "row_for": "neucov.learning.scoring",
    "UNTRAINED_SUFFIX": "neucov.learning.scoring",
    "untrained_label": "neucov.learning.scoring",
    "trial_halves": "neucov.learning.table2",
    "fit_closed_form_scale": "neucov.learning.loss",
}
__all__ = sorted(_EXPORTS)


__getattr__ = lazy_exports("neucov.learning", _EXPORTS, globals())
