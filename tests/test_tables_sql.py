"""Delta tables (schemas, keyed merges, versions) and the DuckDB SQL layer."""

import datetime as dt

import numpy as np
import pytest

from neucov import tables
from neucov.errors import DataError
from neucov.sql import connect


def _cov_row(frame, cov, config_hash="h1", engine="open3d"):
    row = {f.name: None for f in tables.SCHEMAS["covariances"]}
    row.update(
        frame=frame,
        split="train",
        n_trials=10,
        cov=cov,
        mean=np.arange(6.0),
        cov_centered=cov,
        cov_hessian=2 * cov,
        cov_censi=3 * cov,
        regime="paper",
        cov_converged=cov,
        n_converged=9,
        p_wrong_minimum=0.1,
        n_scan_points=100,
        n_map_points=50,
        n_map_scans=30,
        edge_policy="skip",
        partial_map=False,
        frac_off=0.1,
        mean_fitness=0.9,
        mean_inlier_rmse=0.05,
        mean_iterations=12.0,
        engine=engine,
        config_hash=config_hash,
        seconds=1.5,
        created_at=dt.datetime.now(dt.UTC),
    )
    return row


def _random_cov(rng):
    a = rng.normal(size=(6, 6))
    return a @ a.T + 1e-3 * np.eye(6)


def test_round_trip_and_macros_match_numpy(tmp_path):
    rng = np.random.default_rng(0)
    covs = {f: _random_cov(rng) for f in range(5)}
    root = tmp_path / "covariances"
    table = tables.to_table("covariances", [_cov_row(f, c) for f, c in covs.items()], "07")
    tables.write(root, "covariances", table, {"config_hash": "h1"})
    assert tables.history(root)[0]["config_hash"] == "h1"
    # The partition value stays a string ("07", not 7).
    con = connect({"covariances": root})
    got = con.sql(
        "SELECT sequence, frame, cov_at(cov, 0, 5) AS c05, cov_el(cov, 'yaw', 'x') AS c50,"
        " cov_trace(cov) AS tr, cov_std(cov, 2) AS s2, cov_std_axes(cov) AS sd,"
        " cov_matrix(cov) AS m, typeof(cov) AS t FROM covariances ORDER BY frame"
    ).fetchall()
    for seq, frame, c05, c50, tr, s2, sd, m, t in got:
        c = covs[frame]
        assert seq == "07" and t == "DOUBLE[36]"
        assert c05 == pytest.approx(c[0, 5]) and c50 == pytest.approx(c[5, 0])
        assert tr == pytest.approx(np.trace(c)) and s2 == pytest.approx(np.sqrt(c[2, 2]))
        np.testing.assert_allclose(sd, np.sqrt(np.diag(c)))
        np.testing.assert_allclose(np.array(m), c)


def test_wrong_array_length_is_named(tmp_path):
    row = _cov_row(0, np.eye(6))
    row["mean"] = np.zeros(5)
    with pytest.raises(DataError, match="column mean has 5 values, expected 6"):
        tables.to_table("covariances", [row])


def test_empty_tables_are_queryable(tmp_path):
    con = connect({name: tmp_path / name for name in tables.SCHEMAS})
    for name in tables.SCHEMAS:
        assert con.sql(f"SELECT count(*) FROM {name}").fetchall() == [(0,)]
    cols = [c[0] for c in con.sql("DESCRIBE covariances").fetchall()]
    assert {"sequence", "frame", "cov", "split", "engine"} <= set(cols)


def test_a_table_written_before_the_closed_forms_at_the_icp_result_still_reads(tmp_path):
    """A release added cov_hessian_icp and cov_censi_icp: a table without them reads them as
    NULL through SQL, and the store's rows as NaN; the next write adds the columns."""
    from deltalake import write_deltalake

    from neucov.store import CovarianceStore

    rng = np.random.default_rng(1)
    root = tmp_path / "covariances"
    new = tables.to_table("covariances", [_cov_row(1, _random_cov(rng))], "00")
    old = new.drop_columns(["cov_hessian_icp", "cov_censi_icp"])
    write_deltalake(str(root), old, partition_by=["sequence"])
    con = connect({"covariances": root})
    assert con.sql(
        "SELECT cov_hessian_icp IS NULL, cov_censi_icp IS NULL FROM covariances"
    ).fetchall() == [(True, True)]
    con.close()
    (row,) = CovarianceStore({"covariances": str(root)}).rows("h1", "open3d")
    assert np.isnan(row.Y_hessian_icp).all() and np.isfinite(row.Y_hessian).all()
    C = _random_cov(rng)
    added = _cov_row(2, C)
    added.update(cov_hessian_icp=C, cov_censi_icp=C)
    tables.write(root, "covariances", tables.to_table("covariances", [added], "00"))
    rows = CovarianceStore({"covariances": str(root)}).rows("h1", "open3d")
    assert np.isnan(rows[0].Y_hessian_icp).all()
    np.testing.assert_allclose(rows[1].Y_hessian_icp, C)


def test_the_store_refuses_a_damaged_table_instead_of_returning_no_rows(tmp_path):
    from neucov.store import CovarianceStore

    root = tmp_path / "covariances"
    tables.write(
        root, "covariances", tables.to_table("covariances", [_cov_row(1, np.eye(6))], "00")
    )
    store = CovarianceStore({"covariances": str(root)})
    assert len(store.rows("h1", "open3d")) == 1
    (root / "_delta_log" / "00000000000000000001.json").write_text("{not json")
    with pytest.raises(DataError, match="covariances table cannot be read: .*Json"):
        store.rows("h1", "open3d")
