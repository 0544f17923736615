"""The SQL cookbook (docs/sql.md) runs, as printed, on tables the project generated itself."""

import re
from pathlib import Path

import numpy as np
import pytest

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.generation import job as generate
from neucov.sql import connect

COOKBOOK = Path(__file__).resolve().parents[1] / "docs" / "sql.md"


def cookbook() -> list[str]:
    blocks = re.findall(r"```sql\n(.*?)```", COOKBOOK.read_text(), flags=re.S)
    statements = [s.strip() for block in blocks for s in block.split(";")]
    return [
        s for s in statements if s and not all(line.startswith("--") for line in s.splitlines())
    ]


@pytest.fixture(scope="module")
def tables_of_both_engines(sim_root, tmp_path_factory):
    roots = {n: tmp_path_factory.mktemp(n) for n in (*generate.TABLES, "predictions", "kf_results")}
    reader = KittiOdometryReader(sim_root, "00")
    for engine in ("open3d", "fast"):
        cfg = build_config(
            {
                "local_map": {
                    "n_prev": 4,
                    "n_next": 2,
                    "scan_voxel_m": 0.5,
                    "edge_policy": "partial",
                },
                "perturbation": {"n_trials": 4},
                "icp": {"engine": engine},
                "split": {"n_train": 4, "n_val": 1, "n_test": 1},
                "generation": {"shard_size": 6},
            }
        )
        shards, _ = generate.plan_generation({"00": list(range(20, 26))}, cfg)
        for shard in shards:
            generate.process_shard(reader, shard, cfg, roots)
    return roots


@pytest.mark.slow
def test_every_cookbook_query_runs_and_answers(tables_of_both_engines):
    queries = cookbook()
    assert len(queries) >= 6
    con = connect(tables_of_both_engines)
    results = {q: con.sql(q).fetchall() for q in queries}
    most_uncertain = next(r for q, r in results.items() if "sigma_x_m" in q)
    assert len(most_uncertain) == 10
    assert [r[2] for r in most_uncertain] == sorted((r[2] for r in most_uncertain), reverse=True)
    failure_rate = next(r for q, r in results.items() if "failure_rate" in q)
    assert failure_rate == [("00", 0, 12, 0.0)]
    query = next(q for q in results if "cov_matrix" in q)
    frame = int(re.search(r"frame = (\d+)", query)[1])
    rows = results[query]
    assert len(rows) == 12  # one 6x6 matrix per engine, a row of 6 at a time
    covs = [
        np.array(c).reshape(6, 6)
        for (c,) in con.sql(f"SELECT cov FROM covariances WHERE frame = {frame}").fetchall()
    ]
    first = np.array([r[0] for r in rows[:6]])
    assert any(np.array_equal(first, Y) for Y in covs)
    agreement = next(r for q, r in results.items() if "engine = 'fast'" in q)
    assert len(agreement) == 6
    for _seq, _frame, std_open3d, std_fast in agreement:
        np.testing.assert_allclose(std_fast, std_open3d, rtol=0.05, atol=1e-3)
    # The bias share, recomputed from the trials table: n/(n-1) mean^2 / Y_ii, Y = sum xi xi^T /
    # (n-1), is (sum xi_i)^2 / (n sum xi_i^2) for each scan.
    share = next(r for q, r in results.items() if "bias_share_x" in q)
    trials = con.sql("SELECT config_hash, engine, frame, xi_err FROM trials").fetchall()
    per_scan: dict = {}
    for config_hash, engine, frame, xi in trials:
        per_scan.setdefault((config_hash, engine, frame), []).append(xi)
    for config_hash, scans, share_x, share_yaw in share:
        xs = [np.array(v) for (h, _, _), v in per_scan.items() if h == config_hash]
        assert scans == len(xs) == 12
        for axis, value in ((0, share_x), (5, share_yaw)):
            expected = [x[:, axis].sum() ** 2 / (len(x) * (x[:, axis] ** 2).sum()) for x in xs]
            assert value == pytest.approx(np.median(expected), rel=1e-9)
