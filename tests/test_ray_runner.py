"""`generation.task_runner=ray` on a real local Ray cluster (started by the runner, two CPUs):
the shards run in Ray worker processes, and the rows equal an in-process run's bit for bit."""

import os
import re
import time

import numpy as np
import pytest
from test_generate_flow import _flow_run, _in_process_rows, _rows

pytestmark = [pytest.mark.slow, pytest.mark.services]


def test_flow_on_a_local_ray_cluster_equals_an_in_process_run(
    prefect_harness, sim_root, catalog_for, monkeypatch, capfd
):
    pytest.importorskip("prefect_ray", reason="the ray extra: pip install 'neucov[ray]'")
    import ray

    # Ray's workers are separate processes: they must talk to the same Prefect server.
    monkeypatch.setenv("PREFECT_API_URL", prefect_harness)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    catalog = catalog_for(sim_root)
    try:
        summary = _flow_run(catalog, "ray")
        time.sleep(2)  # Ray forwards its workers' log lines from a monitor thread
    finally:
        if ray.is_initialized():
            ray.shutdown()
    # The shards ran as Ray tasks in worker processes: Ray tags each forwarded line with the
    # task and the worker's pid.
    out = capfd.readouterr()
    pids = {int(p) for p in re.findall(r"\(run_shard pid=(\d+)\)", out.out + out.err)}
    assert pids and os.getpid() not in pids, (out.out + out.err)[-2000:]
    assert summary["done"] == 10 and summary["failed"] == 0 and summary["shards_failed"] == 0

    got, want = _rows(catalog), _in_process_rows(catalog_for, sim_root, catalog)
    assert [r[0] for r in got] == [r[0] for r in want] and len(got) == 10
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(got, want, strict=True))
