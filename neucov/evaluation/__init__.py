"""Kalman filter evaluation: what predicted covariances are worth inside an IMU + ICP filter.

Modules: localizer (ICP of a scan against its prior local map), motion (IMU source and
extrinsic), strategies (measurement covariances: fixed, predicted, oracle, hessian, censi),
fusion (the shared ICP chain and the filter runs), sequence (one sequence, metrics), tuning (the
filter's IMU noise chosen on validation sequences), stage (the stages in order, the config
factory), report (kf_results rows, the paper's Table 3),
prediction_error (the filter's one-step prediction error: the deployment regime's start
distribution), trajectory_plots (the figures).
"""

from neucov.evaluation.localizer import IcpMeasurement, MapLocalizer
from neucov.evaluation.motion import (
    MotionInput,
    imu_extrinsic,
    imu_timeline,
    matched_settings,
    motion_input,
    read_imu_to_velo,
)
from neucov.evaluation.prediction_error import (
    PredictionError,
    chain_prediction_errors,
    plot_prediction_error,
    pooled,
    prediction_errors,
)
from neucov.evaluation.report import (
    evaluation_hash,
    kf_rows,
    label,
    results_table,
    run_summary,
    summary_markdown,
    table_markdown,
    write_kf_results,
)
from neucov.evaluation.sequence import (
    MEASUREMENT_MODES,
    PreparedSequence,
    SequenceEvaluation,
    StrategyResult,
    evaluate_sequence,
    filter_sequence,
    prepare_sequence,
)
from neucov.evaluation.stage import evaluate, evaluation_frames, make_localizer, prepare
from neucov.evaluation.strategies import (
    STRATEGIES,
    CovariancePredictor,
    StrategyCovariances,
    TableCovariances,
    build_strategies,
    check_positive_definite,
    load_table_covariances,
)
from neucov.evaluation.tuning import NoisePoint, NoiseTuning, tune_imu_noise

__all__ = [
    "PredictionError",
    "chain_prediction_errors",
    "plot_prediction_error",
    "pooled",
    "prediction_errors",
    "MEASUREMENT_MODES",
    "STRATEGIES",
    "CovariancePredictor",
    "IcpMeasurement",
    "MapLocalizer",
    "MotionInput",
    "NoisePoint",
    "NoiseTuning",
    "PreparedSequence",
    "SequenceEvaluation",
    "StrategyCovariances",
    "StrategyResult",
    "TableCovariances",
    "build_strategies",
    "check_positive_definite",
    "evaluate",
    "evaluate_sequence",
    "filter_sequence",
    "prepare",
    "prepare_sequence",
    "tune_imu_noise",
    "evaluation_frames",
    "evaluation_hash",
    "imu_extrinsic",
    "kf_rows",
    "label",
    "run_summary",
    "summary_markdown",
    "load_table_covariances",
    "make_localizer",
    "imu_timeline",
    "matched_settings",
    "motion_input",
    "read_imu_to_velo",
    "results_table",
    "table_markdown",
    "write_kf_results",
]
