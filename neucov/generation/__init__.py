"""Stage 1, dataset generation: local maps, perturbed starts, Monte Carlo ICP, the covariance
estimate, closed forms and splits, written to the covariances table.

The entry function is `neucov.generation.job.process_shard` (with `plan` / `dry_run` around
it; the flows in `neucov.flows.generate` run shards). What other stages may use is exported
here: the start-distribution regime check, and the one builder of a scan's ICP problem.
"""

from neucov.generation.localmap import LocalMapConfig, ProblemBuilder, ScanProblem, mapping_pose
from neucov.generation.regime import REGIMES, RegimeMismatchError, check_regime

__all__ = [
    "REGIMES",
    "LocalMapConfig",
    "ProblemBuilder",
    "RegimeMismatchError",
    "ScanProblem",
    "check_regime",
    "mapping_pose",
]
