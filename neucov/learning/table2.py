"""The numbers behind Table 2: KL per scan (floored and bare), the Monte Carlo noise reference,
and the per-segment breakdown.

KL divergences between ICP covariances are heavy-tailed (DESIGN.md: two estimates of the same scan
differ by KL 2 to 36), so a mean is set by a few scans; Table 2 reports the median beside the
mean, each with the resolution floor of neucov.learning.loss (the regularisation the loss uses)
and bare (only the jitter that keeps a matrix factorisable).

Noise reference: the trials of every test scan are split into two halves (even and odd trial
numbers), each half gives its own Y, and KL(Y_even || Y_odd) is computed like any method's. It
is what two equally good, independent Monte Carlo estimates disagree by: a predictor cannot be
judged finer than this, and a KL near it is as good as the target's own noise allows.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from neucov.errors import DataError
from neucov.learning.loss import directed_kl


def kl_per_scan(
    Y_hat: np.ndarray,
    Y_gt: np.ndarray,
    floored: bool = True,
    direction: str = "prediction_to_target",
) -> np.ndarray:
    """(B,) KL(N(0, Y_hat) || N(0, Y_gt)) of each scan (or, ``direction``
    "target_to_prediction", KL(N(0, Y_gt) || N(0, Y_hat))); NaN where a matrix cannot be
    factorised.

    floored : with the resolution floor of neucov.learning.loss on both sides (the loss's
        regularisation), else bare (jitter only).
    """
    Y_hat = np.asarray(Y_hat, dtype=np.float64)
    Y_gt = np.asarray(Y_gt, dtype=np.float64)
    out = np.full(len(Y_hat), np.nan)
    kw = {} if floored else {"resolution_var": None}
    for i, (p, g) in enumerate(zip(Y_hat, Y_gt, strict=True)):
        if not (np.isfinite(p).all() and np.isfinite(g).all()):
            continue
        with contextlib.suppress(DataError):  # not factorisable: stays NaN
            out[i] = float(directed_kl(torch.as_tensor(p), torch.as_tensor(g), direction, **kw))
    return out


def half_covariances(xi_err: np.ndarray, map_draws: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The paper's uncentred Y of the even and of the odd trials of one scan.

    xi_err : (n, 6) trial errors in trial order, n >= 4. map_draws : the prior-map realisations
    the trials were spread over (trial i on draw i mod map_draws, `LocalMapConfig.map_draws`);
    with more than one the halves are the trials of the even and of the odd draws, so the two
    estimates share no map and their disagreement includes the sampling noise of the draws.
    Returns two (6, 6).
    """
    xi = np.asarray(xi_err, dtype=np.float64)
    if xi.ndim != 2 or xi.shape[1] != 6 or len(xi) < 4:
        raise ValueError(f"half_covariances: expected (n >= 4, 6) errors, got {xi.shape}")
    if map_draws > 1:
        even = (np.arange(len(xi)) % map_draws) % 2 == 0
        a, b = xi[even], xi[~even]
    else:
        a, b = xi[0::2], xi[1::2]
    return a.T @ a / (len(a) - 1), b.T @ b / (len(b) - 1)


def trial_halves(
    trials_root: str | Path,
    keys: Sequence[tuple[str, int]],
    config_hash: str | None = None,
    engine: str | None = None,
    map_draws: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """(B, 6, 6) twice: the half-trial covariances of each (sequence, frame) from the trials
    table (`half_covariances`); NaN for a scan without (at least 4) stored trials."""
    from neucov.sql import connect

    con = connect({"trials": trials_root})
    where, params = [], []
    for column, value in (("config_hash", config_hash), ("engine", engine)):
        if value is not None:
            where.append(f"{column} = ?")
            params.append(value)
    sql = "SELECT sequence, frame, trial, xi_err FROM trials"
    if where:
        sql += " WHERE " + " AND ".join(where)
    rows = con.execute(sql + " ORDER BY sequence, frame, trial", params).fetchall()
    con.close()
    by_key: dict[tuple[str, int], list] = {}
    for seq, frame, _, xi in rows:
        by_key.setdefault((str(seq), int(frame)), []).append(xi)
    A = np.full((len(keys), 6, 6), np.nan)
    B = np.full((len(keys), 6, 6), np.nan)
    for i, key in enumerate(keys):
        xi = by_key.get((str(key[0]), int(key[1])))
        if xi is not None and len(xi) >= 4:
            A[i], B[i] = half_covariances(np.asarray(xi, dtype=np.float64), map_draws)
    return A, B


def frame_segments(dataset_root: Path, sequence: str) -> dict[int, str]:
    """frame -> segment name from a simulated sequence's sim_info.json; {} for other data."""
    info = Path(dataset_root) / "sequences" / sequence / "sim_info.json"
    if not info.is_file():
        return {}
    return {int(r["frame"]): str(r["segment"]) for r in json.loads(info.read_text())["frames"]}


def segment_markdown(per_scan: dict[str, np.ndarray], segments: Sequence[str | None]) -> str:
    """Median floored KL per method (rows) and segment (columns), with the scan counts."""
    names = sorted({s for s in segments if s})
    if not names:
        return ""
    seg = np.asarray([s or "" for s in segments])
    lines = [
        "| method | " + " | ".join(f"{n} ({int((seg == n).sum())})" for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for method, kl in per_scan.items():
        cells = []
        for n in names:
            values = kl[(seg == n) & np.isfinite(kl)]
            cells.append(f"{np.median(values):.4g}" if len(values) else "-")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
