"""Start-distribution regimes: what the Monte Carlo covariance describes, and keeping them apart.

The start distribution O of the trials decides the covariance (DESIGN.md, "Start-distribution
regimes"). "paper" is the paper's 1 m / 5 deg: recovery from a far start, wrong minima included.
"deployment" is the filter's own one-step prediction error: in the filter, ICP of scan k starts
from the IMU prediction of pose k, so the covariance the filter needs is the spread of ICP's
result from starts drawn like that prediction's error, which the evaluation stage measures
(`neucov.evaluation.prediction_errors`, `neucov.evaluation.chain_prediction_errors`).

Each regime has its own config hash (the regime is a field of the perturbation section); a stage
that would mix them (a model trained on one regime evaluated or fed to the filter with the
other) calls :func:`check_regime`, which raises :class:`RegimeMismatchError`.
"""

from __future__ import annotations

from collections.abc import Iterable

from neucov.errors import NeucovError

REGIMES = ("paper", "deployment")


class RegimeMismatchError(NeucovError):
    """Two stages describe different start distributions and must not be combined."""


def check_regime(expected: str, found: str | Iterable[str | None] | None, what: str) -> None:
    """Raise RegimeMismatchError when `found` (one regime or several) is not `expected`.

    None (a source that does not record its regime, e.g. a table written before regimes existed
    or a test double) is accepted: only a recorded, different regime is refused.

    Parameters
    ----------
    expected : the regime of the stage's configuration (perturbation.regime).
    found : the regime(s) recorded by what the stage reads.
    what : the source, for the message ("model models:/...", "covariances table ...").
    """
    values = [found] if isinstance(found, str) or found is None else list(found)
    other = sorted({str(v) for v in values if v is not None and v != expected})
    if other:
        raise RegimeMismatchError(
            f"{what} was made under start-distribution regime {other}, but this configuration's "
            f"regime is {expected!r}: a covariance of one regime describes a different ICP start "
            "distribution and cannot stand in for the other. Use the matching profile (or "
            "--set perturbation.regime=...) or regenerate/retrain under this regime."
        )
