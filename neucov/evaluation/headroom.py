"""How much of the attainable gain each strategy takes: its share of the fixed -> honest-oracle gap.

    share_s = (ADE_fixed - ADE_s) / (ADE_fixed - ADE_oracle_other_draws)

0 is the deployable fixed covariance (the training split's mean), 1 is the honest ceiling, the
per-scan Monte Carlo covariance from the map draws the filter does not use
(neucov.draws); a strategy below 0 is worse than fixed, one above 1 knows more than a
predictor can (oracle_own_map, which holds the filter's own map error, is above 1).

The ADEs are means over the runs (sequence, seed) in which fixed, the ceiling and the strategy
all ran, so every share compares the same drives.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

#: The gap's ends.
BASELINE = "fixed"
CEILING = "oracle_other_draws"


@dataclass(frozen=True)
class GapShare:
    """One strategy's share of the gap, over ``n_runs`` paired runs.

    share : (ADE_fixed - ADE_s) / (ADE_fixed - ADE_ceiling); NaN when no run pairs or the gap is
        not positive (the ceiling no better than fixed: there is nothing to share).
    ade_m, ade_fixed_m, ade_ceiling_m : the mean ADEs over those runs, metres.
    """

    strategy: str
    share: float
    n_runs: int
    ade_m: float
    ade_fixed_m: float
    ade_ceiling_m: float


def gap_share(ade_s: float, ade_fixed: float, ade_ceiling: float) -> float:
    """(ADE_fixed - ADE_s) / (ADE_fixed - ADE_ceiling); NaN when the gap is not positive."""
    gap = ade_fixed - ade_ceiling
    if not (math.isfinite(gap) and gap > 0 and math.isfinite(ade_s)):
        return math.nan
    return (ade_fixed - ade_s) / gap


def gap_shares(
    rows: Sequence[Mapping[str, Any]],
    baseline: str = BASELINE,
    ceiling: str = CEILING,
) -> dict[str, GapShare]:
    """Each strategy's share of the ``baseline`` -> ``ceiling`` gap from kf_results rows (dicts
    with strategy, ade_m, skipped_reason and, where several, sequence and seed), in the order the
    strategies first appear. Skipped rows and non-finite ADEs are left out; each strategy's
    share uses the runs where it, the baseline and the ceiling all have an ADE."""
    ade: dict[str, dict[tuple[Any, Any], float]] = {}
    for r in rows:
        value = r.get("ade_m")
        if r.get("skipped_reason") is not None or value is None or not math.isfinite(value):
            continue
        ade.setdefault(str(r["strategy"]), {})[(r.get("sequence"), r.get("seed"))] = float(value)
    base, top = ade.get(baseline, {}), ade.get(ceiling, {})
    out = {}
    for strategy, runs in ade.items():
        keys = sorted(set(runs) & set(base) & set(top), key=str)
        n = len(keys)
        if n == 0:
            out[strategy] = GapShare(strategy, math.nan, 0, math.nan, math.nan, math.nan)
            continue
        a = sum(runs[k] for k in keys) / n
        f = sum(base[k] for k in keys) / n
        c = sum(top[k] for k in keys) / n
        out[strategy] = GapShare(strategy, gap_share(a, f, c), n, a, f, c)
    return out
