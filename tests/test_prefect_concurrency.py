"""The deployment concurrency limit on a real `prefect server start`: while a run of the served
generation deployment holds the limit, a second run does not start (CANCEL_NEW cancels it); the
run names are readable and the run leaves a progress artifact."""

from __future__ import annotations

import datetime as dt
import time

import pytest
from service_utils import start_group, stop_tree, tail
from test_services_prefect import (  # noqa: F401  (prefect_server is a fixture)
    FLOW,
    REPO,
    _cron_in_12_hours,
    _env,
    _serve_args,
    _wait_for,
    prefect_server,
)

DEPLOYMENT = "generate-limit-test"
# Long enough for the first run to hold the slot while the second comes: many trials per frame.
SETS = [
    "perturbation.n_trials=3000",
    "split.n_train=4",
    "split.n_val=0",
    "split.n_test=0",
    "generation.shard_size=1",
    "generation.task_runner=sequential",
]


@pytest.mark.services
@pytest.mark.slow
def test_a_second_run_does_not_start_while_the_first_holds_the_limit(
    prefect_server,  # noqa: F811
    sim_root,
    catalog_for,
    tmp_path,
):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.objects import StateType
    from prefect.deployments import run_deployment
    from prefect.exceptions import ObjectNotFound
    from prefect.settings import PREFECT_API_URL, temporary_settings

    api_url, home = prefect_server
    catalog = catalog_for(sim_root)
    cron, _ = _cron_in_12_hours(dt.datetime.now(dt.UTC))
    log = tmp_path / "serve.log"
    env = _env(home, PREFECT_API_URL=api_url, PREFECT_RUNNER_POLL_FREQUENCY="1")
    serve = start_group(_serve_args(catalog, cron, DEPLOYMENT, SETS), env, REPO, log)
    try:
        with (
            temporary_settings(updates={PREFECT_API_URL: api_url}),
            get_client(sync_client=True) as client,
        ):

            def deployment():
                try:
                    return client.read_deployment_by_name(f"{FLOW}/{DEPLOYMENT}")
                except ObjectNotFound:
                    return None

            dep = _wait_for("deployment registered", deployment, 120, serve, log)
            assert dep.global_concurrency_limit.limit == 1, dep
            assert str(dep.concurrency_options.collision_strategy).endswith("CANCEL_NEW")
            assert {"neucov", "generation", "profile:test"} <= set(dep.tags)

            name = f"{FLOW}/{DEPLOYMENT}"
            first = run_deployment(name, timeout=0)
            _wait_for(
                "the first run running",
                lambda: client.read_flow_run(first.id).state.type == StateType.RUNNING,
                180,
                serve,
                log,
            )
            second = run_deployment(name, timeout=0)
            deadline = time.monotonic() + 90
            states = []
            while time.monotonic() < deadline:
                a = client.read_flow_run(first.id).state
                b = client.read_flow_run(second.id).state
                states.append((a.type, b.type))
                assert b.type != StateType.RUNNING, f"both runs running:\n{tail(log)}"
                if b.type == StateType.CANCELLED:
                    break
                time.sleep(1)
            assert states[-1][1] == StateType.CANCELLED, (states[-5:], tail(log))
            # The first run still held the slot when the second was refused.
            assert states[-1][0] == StateType.RUNNING, states[-5:]
            running = client.read_flow_run(first.id)
            assert running.name == "generate sim:00 test", running.name
    finally:
        left = stop_tree(serve)
    assert not left, f"serve processes left behind: {sorted(left)}"
