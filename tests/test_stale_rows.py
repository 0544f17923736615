"""Rows built from inputs that changed since they were written (a scan truncated, then fixed) are
built again by the next run, replacing the old rows and their trials; the old versions stay in
the tables' history. Compared with an uninterrupted run on the good data, bit for bit."""

import sys
from pathlib import Path

import numpy as np
import pytest

from neucov import tables
from neucov.datasets import KittiOdometryReader
from neucov.generation import job as generate
from neucov.sql import connect

sys.path.insert(0, str(Path(__file__).parent))
import gen_worker  # noqa: E402

pytestmark = pytest.mark.slow


def _rows(tables_root):
    """frame -> (split, cov, n_map_scans, [(trial, xi_init, xi_err, iterations), ...])."""
    con = connect(gen_worker.roots(str(tables_root)))
    covs = con.sql(
        "SELECT frame, split, cov, n_map_scans FROM covariances ORDER BY frame"
    ).fetchall()
    trials = con.sql(
        "SELECT frame, trial, xi_init, xi_err, iterations FROM trials ORDER BY frame, trial"
    ).fetchall()
    keys = [(t[0], t[1]) for t in trials]
    assert len(keys) == len(set(keys)), "duplicate trial rows"
    assert len({c[0] for c in covs}) == len(covs), "duplicate covariance rows"
    return {
        f: (s, np.array(c), n, [(t[1], t[2], t[3], t[4]) for t in trials if t[0] == f])
        for f, s, c, n in covs
    }


def _assert_identical(got, want):
    assert sorted(got) == sorted(want)
    for f in want:
        assert got[f][0] == want[f][0], f"frame {f}: split"
        assert np.array_equal(got[f][1], want[f][1]), f"frame {f}: covariance differs"
        assert got[f][2] == want[f][2], f"frame {f}: map scans {got[f][2]} != {want[f][2]}"
        assert len(got[f][3]) == len(want[f][3]) == gen_worker.CFG["perturbation"]["n_trials"]
        for a, b in zip(got[f][3], want[f][3], strict=True):
            assert a[0] == b[0] and a[3] == b[3], f"frame {f} trial {a[0]}"
            assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2]), f"frame {f}"


def _run(sim, root, **kw):
    cfg = gen_worker.config(5)
    reader = KittiOdometryReader(sim, "00")
    (shard,) = generate.plan({"00": reader}, cfg, ["00"], {"00": (10, 14)})[0]
    return generate.process_shard(reader, shard, cfg, gen_worker.roots(str(root)), **kw)


def test_a_fixed_scan_rebuilds_every_row_whose_map_lacked_it(sim_root, sim_copy, tmp_path):
    gen_worker.main(str(sim_root), str(tmp_path / "ref"), "10:14", 5)
    want = _rows(tmp_path / "ref")

    bad = sim_copy / "sequences" / "00" / "velodyne" / "000012.bin"
    good = bad.read_bytes()
    bad.write_bytes(good[:-7])  # not a whole number of points: the scan does not load
    root = tmp_path / "t"
    first = _run(sim_copy, root)
    assert (first.done, first.failed) == (4, 1)
    broken = _rows(root)
    # Frame 12 is in the local maps (4 previous, 2 next scans) of 10, 11, 13 and 14.
    assert {f: broken[f][2] for f in broken} == {10: 5, 11: 5, 13: 5, 14: 5}
    version_broken = tables.version(root / "covariances")

    bad.write_bytes(good)
    reader = KittiOdometryReader(sim_copy, "00")
    roots = gen_worker.roots(str(root))
    stale = generate.stale_rows({"00": reader}, roots)
    assert sorted(r["frame"] for r in stale) == [10, 11, 13, 14]
    cfg = gen_worker.config(5)
    shards, _ = generate.plan({"00": reader}, cfg, ["00"], {"00": (10, 14)})
    dry = generate.dry_run(shards, cfg, roots, readers={"00": reader})
    assert dry.stale == {"00": 4} and dry.todo == 5
    assert "4 stale row(s) will be rebuilt" in dry.markdown()
    # Kept on request: only the failed frame, whose inputs changed, is retried.
    kept = _run(sim_copy, root, rebuild_stale=False)
    assert (kept.done, kept.rebuilt, kept.failed) == (1, 0, 0)
    assert len(generate.stale_rows({"00": reader}, roots)) == 4

    again = _run(sim_copy, root)
    assert (again.done, again.rebuilt, again.failed, again.skipped) == (4, 4, 0, 1)
    _assert_identical(_rows(root), want)
    assert generate.stale_rows({"00": reader}, roots) == []
    con = connect(roots)
    assert con.sql("SELECT count(*) FROM failures WHERE resolved_at IS NULL").fetchall() == [(0,)]
    # The rows built from the 5-scan maps stay readable as the version they were.
    old = tables.read(root / "covariances", "covariances", ["frame", "n_map_scans"],
                      version=version_broken).to_pylist()  # fmt: skip
    assert sorted((r["frame"], r["n_map_scans"]) for r in old) == [(10, 5), (11, 5), (13, 5),
                                                                   (14, 5)]  # fmt: skip
    # Nothing left to do: a further run rebuilds nothing and commits nothing.
    v = tables.version(root / "covariances")
    last = _run(sim_copy, root)
    assert (last.done, last.rebuilt, last.skipped) == (0, 0, 5)
    assert tables.version(root / "covariances") == v
