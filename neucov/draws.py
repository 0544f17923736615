"""A scan's Monte Carlo covariance from chosen map draws: the honest oracle, and ICP's errors on
the filter's own map.

A scan's trials are spread over K realisations of its prior map (`LocalMapConfig.map_draws`):
trial i registers against draw i mod K (neucov.generation.montecarlo.run_trials), so the trials
table records each trial's draw through its index and the configuration's K (in its hash).
Draw 0 is the map the filter localizes against. In the deployment regime a scan's trials on one
map all land near one minimum, so the covariance over all draws, the table's ``cov``, partly
holds the error b_0 of the very measurement the filter fuses: an oracle that knows it. The
covariance over the draws 1..K-1 only estimates E[b b^T | scan] from maps the filter does not
use: the most a predictor that sees the scan (and its map) can know, the honest ceiling.

Both use the paper's uncentred estimator, Y = 1/(m-1) sum_i xi_i xi_i^T over the m trials kept,
twist order [u; omega], scan frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from neucov.errors import DataError
from neucov.store import CovarianceStore

#: The map the filter localizes against (neucov.generation.localmap.build's draw 0).
FILTER_DRAW = 0


def map_draw(trial: np.ndarray | int, map_draws: int) -> np.ndarray:
    """The map draw each trial index registered against (run_trials: trial i -> i mod K)."""
    if map_draws < 1:
        raise DataError(f"map_draws must be >= 1, got {map_draws}")
    return np.asarray(trial, dtype=np.int64) % int(map_draws)


@dataclass(frozen=True)
class TrialErrors:
    """Trial rows of one configuration: sequence (N,), frame (N,), trial (N,), xi_err (N, 6)."""

    sequence: np.ndarray
    frame: np.ndarray
    trial: np.ndarray
    xi_err: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    def select(self, keep: np.ndarray) -> TrialErrors:
        return TrialErrors(
            self.sequence[keep], self.frame[keep], self.trial[keep], self.xi_err[keep]
        )


def load_trial_errors(
    store: CovarianceStore,
    config_hash: str,
    engine: str,
    sequences: Sequence[str] | None = None,
) -> TrialErrors:
    """The trials table's rows of ``config_hash`` and ``engine`` (optionally some sequences),
    ordered by sequence, frame and trial. An absent trials table gives no rows.

    Raises
    ------
    DataError : the store names no trials table.
    """
    from neucov.sql import connect

    root = store.uri("trials")
    con = connect({"trials": root})
    try:
        where = "config_hash = $h AND engine = $e"
        params: dict[str, object] = {"h": config_hash, "e": engine}
        if sequences is not None:
            where += " AND list_contains($s, sequence)"
            params["s"] = [str(s) for s in sequences]
        rows = con.execute(
            f"SELECT sequence, frame, trial, xi_err FROM trials WHERE {where} "
            "ORDER BY sequence, frame, trial",
            params,
        ).fetchall()
    finally:
        con.close()
    if not rows:
        return TrialErrors(
            np.zeros(0, dtype=object), np.zeros(0, int), np.zeros(0, int), np.zeros((0, 6))
        )
    seq, frame, trial, xi = zip(*rows, strict=True)
    return TrialErrors(
        np.array(seq, dtype=object),
        np.array(frame, dtype=np.int64),
        np.array(trial, dtype=np.int64),
        np.array([np.asarray(x, dtype=np.float64) for x in xi]).reshape(-1, 6),
    )


def draw_covariances(
    frames: Sequence[int],
    errors: TrialErrors,
    map_draws: int,
    exclude: Sequence[int] = (FILTER_DRAW,),
) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's uncentred Monte Carlo covariance over the trials whose map draw is not in
    ``exclude`` (the errors of one sequence).

    Returns (covariances (F, 6, 6), NaN where a frame has fewer than two such trials; the number
    of trials used per frame (F,)).
    """
    draws = map_draw(errors.trial, map_draws)
    kept = errors.select(~np.isin(draws, list(exclude)))
    out = np.full((len(frames), 6, 6), np.nan)
    counts = np.zeros(len(frames), dtype=np.int64)
    for k, f in enumerate(frames):
        xi = kept.xi_err[kept.frame == int(f)]
        counts[k] = len(xi)
        if len(xi) >= 2:
            Y = xi.T @ xi / (len(xi) - 1)
            out[k] = 0.5 * (Y + Y.T)
    return out, counts
