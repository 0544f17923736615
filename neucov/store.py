"""The covariance store: the one reader of the covariances table, with one rule.

Every stage that needs covariance rows (the training set, Table 2's closed-form rows, the Kalman
strategies) reads them here: the rows of one configuration hash and one engine, the newest row
per (sequence, frame) when a table holds several (rows are insert-only, so this only matters for
tables written before the merge key existed). The store also names the companion tables
(trials, predictions, kf_results, ...) so a stage takes one object instead of a catalog.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from neucov.errors import DataError

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class CovarianceRow:
    """One reference scan's row: which scan, its split, the Monte Carlo covariance (the paper's
    Y) and the closed-form estimates at the ground-truth pose (``Y_hessian``, ``Y_censi``: a
    reference) and at an ICP result of the regime's start law (``*_icp``: what a deployed system
    has), [u; omega] order, m^2 / rad^2. A closed form the table lacks is NaN (rows written
    before a column existed)."""

    sequence: str
    frame: int
    split: str
    Y: np.ndarray
    Y_hessian: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan), repr=False)
    Y_censi: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan), repr=False)
    regime: str | None = None
    Y_hessian_icp: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan), repr=False)
    Y_censi_icp: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan), repr=False)
    Y_regrid_icp: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan), repr=False)

    def closed_form(self, method: str) -> np.ndarray:
        """(6, 6) the closed form ``method``: "hessian", "censi", "hessian_icp", "censi_icp",
        "regrid_icp" (shifted voxel grids at the ICP result, neucov.generation.regrid)."""
        if method not in CLOSED_FORMS:
            raise DataError(f"unknown closed form {method!r}; expected one of {CLOSED_FORMS}")
        return getattr(self, f"Y_{method}")


#: The closed-form columns of a covariance row, at ground truth and at the ICP result (the
#: shifted grids' "regrid_icp" beside the closed forms proper: a hybrid may take it alike).
CLOSED_FORMS = ("hessian", "censi", "hessian_icp", "censi_icp", "regrid_icp")


def icp_closed_form(method: str | None) -> str | None:
    """The closed form a hybrid taking ``method`` ("hessian", "regrid") reads from a covariance
    row: the one at the ICP result ("hessian_icp"), never one at ground truth; None stays None."""
    return None if method is None else f"{method}_icp"


def _matrix(value) -> np.ndarray:
    if value is None:
        return np.full((6, 6), np.nan)
    return np.asarray(value, dtype=np.float64).reshape(6, 6)


@dataclass(frozen=True)
class CovarianceStore:
    """The tables of one tables root, by name (``covariances``, ``trials``, ``predictions``,
    ``kf_results``, ...), and the covariances table's Delta version to read (None: newest)."""

    tables: Mapping[str, str]
    version: int | None = None

    def uri(self, name: str) -> str:
        try:
            return str(self.tables[name])
        except KeyError:
            raise DataError(f"the covariance store has no table {name!r}") from None

    def at_version(self, version: int | None) -> CovarianceStore:
        return CovarianceStore(self.tables, version)

    def rows(
        self,
        config_hash: str,
        engine: str,
        *,
        split: str | None = None,
        sequence: str | None = None,
    ) -> list[CovarianceRow]:
        """The rows of ``config_hash`` and ``engine`` (optionally one split or one sequence),
        ordered by sequence and frame, the newest row per (sequence, frame)."""
        import duckdb

        from neucov import tables as tbl
        from neucov.sql import connect, connection_errors

        if split is not None and split not in SPLITS:
            raise DataError(f"unknown split {split!r}; expected one of {SPLITS}")
        root = self.uri("covariances")
        versions = None if self.version is None else {"covariances": int(self.version)}
        con = connect({"covariances": root}, versions)
        try:
            if "covariances" in connection_errors(con):
                why = connection_errors(con)["covariances"]
                raise DataError(f"the covariances table cannot be read: {why}")
            columns = {c[0] for c in con.sql("DESCRIBE covariances").fetchall()}
            if "split" not in columns:
                raise DataError(
                    "the covariances table has no 'split' column: it was not written by "
                    "`neucov generate` (train/val/test selection)",
                    path=root,
                )
            where = ["config_hash = $config_hash", "engine = $engine"]
            params: dict[str, object] = {"config_hash": config_hash, "engine": engine}
            for column, value in (("split", split), ("sequence", sequence)):
                if value is not None:
                    where.append(f"{column} = ${column}")
                    params[column] = value
            # Array columns a table lacks are NULL in the view already (neucov.sql.connect).
            regime = "regime" if "regime" in columns else "NULL AS regime"
            forms = ", ".join(f"cov_{m}" for m in CLOSED_FORMS)
            try:
                rows = con.execute(
                    f"SELECT sequence, frame, split, cov, {regime}, {forms} FROM covariances "
                    f"WHERE {' AND '.join(where)} QUALIFY row_number() OVER "
                    "(PARTITION BY sequence, frame ORDER BY created_at DESC) = 1 "
                    "ORDER BY sequence, frame",
                    params,
                ).fetchall()
            except duckdb.Error as exc:
                # A damaged table: its view raises; say so in neucov's terms, never as no rows.
                why = connection_errors(con).get("covariances")
                if why is None:
                    raise DataError(tbl.describe_read_error(root, exc), path=root) from exc
                raise DataError(f"the covariances table cannot be read: {why}") from None
        finally:
            con.close()
        return [
            CovarianceRow(
                seq,
                int(frame),
                split_,
                _matrix(cov),
                regime=regime,
                **{f"Y_{m}": _matrix(v) for m, v in zip(CLOSED_FORMS, forms, strict=True)},
            )
            for seq, frame, split_, cov, regime, *forms in rows
        ]
