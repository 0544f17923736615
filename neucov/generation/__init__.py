"""Stage 1, dataset generation: local maps, perturbed starts, Monte Carlo ICP, the covariance
estimate, closed forms and splits, written to the covariances table.

The entry function is `neucov.generation.job.process_shard` (with `plan` / `dry_run` around
it; the flows in `neucov.flows.generate` run shards). What other stages may use is exported
here: the start-distribution regime check, the one builder of a scan's ICP problem, the
closed-form covariances and the shifted-grid offsets (the evaluation computes both at each ICP
result).
"""

from neucov.generation.closed_forms import censi_covariance, hessian_covariance, icp_result_pose
from neucov.generation.localmap import LocalMapConfig, ProblemBuilder, ScanProblem, mapping_pose
from neucov.generation.regime import REGIMES, RegimeMismatchError, check_regime
from neucov.generation.regrid import grid_mean_pose, regrid_covariance, regrid_offsets

__all__ = [
    "REGIMES",
    "LocalMapConfig",
    "ProblemBuilder",
    "RegimeMismatchError",
    "ScanProblem",
    "censi_covariance",
    "check_regime",
    "grid_mean_pose",
    "hessian_covariance",
    "icp_result_pose",
    "mapping_pose",
    "regrid_covariance",
    "regrid_offsets",
]
