"""Scheduling on a real Prefect server: `prefect server start`, the product's own
`neucov schedule generate --cron ...` serving the generation deployment, then through the API:
the deployment and its cron schedule, the runs the server's scheduler planned, a triggered run
that completes, the rows it wrote, and a clean shutdown (schedule paused, no process left).
A fast test checks, without a server, the step where served runs broke: the flow shipped to the
run's subprocess by value.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest
from service_utils import free_port, start_group, stop_tree, tail, wait_json

from neucov.config import parse_overrides
from neucov.flows.spec import RunSpec
from neucov.generation import job as generate
from neucov.sql import connect

REPO = Path(__file__).resolve().parents[1]
FLOW = "generate_covariances"
DEPLOYMENT = "generate-covariances-test"
# The `test` profile plus: 5 reference frames of the 30-scan sequence, 6 trials each, 2 shards.
SETS = [
    "perturbation.n_trials=6",
    "split.n_train=3",
    "split.n_val=1",
    "split.n_test=1",
    "generation.shard_size=3",
    "generation.task_runner=sequential",
]
SERVER_START_S = 150  # 15 s on an idle 2-core machine; several times that under load
RUN_TIMEOUT_S = 240


def _env(home: Path, **extra: str) -> dict[str, str]:
    """This process's environment without its PREFECT_* settings (a test harness's API URL must
    not leak into the services), with a private PREFECT_HOME."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(
        PREFECT_HOME=str(home),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        PREFECT_SERVER_UI_ENABLED="false",
        OMP_NUM_THREADS="1",
        **extra,
    )
    return env


@contextlib.contextmanager
def running_prefect_server(
    home: Path, extra_env: Mapping[str, str] | None = None, launcher: Sequence[str] = ()
) -> Iterator[str]:
    """A real `prefect server start` on a free port with its SQLite database in `home`, started
    through `launcher` (a command that execs the rest, e.g. docker/with-secrets.sh) with
    `extra_env`; yields the API URL. Stopped with its whole process tree at the end."""
    port = free_port()
    log = home / "server.log"
    args = [*launcher, sys.executable, "-m", "prefect", "server", "start"]
    args += ["--host", "127.0.0.1", "--port", str(port), "--no-ui", "--analytics-off"]
    proc = start_group(args, _env(home, **(extra_env or {})), home, log)
    try:
        api_url = f"http://127.0.0.1:{port}/api"
        # /health answers without the API auth string (Prefect exempts it for probes).
        assert wait_json(f"{api_url}/health", SERVER_START_S, proc, log) is True
        yield api_url
    finally:
        left = stop_tree(proc)
    assert not left, f"prefect server processes left behind: {sorted(left)}"


@pytest.fixture(scope="module")
def prefect_server(tmp_path_factory):
    """A real `prefect server start` on a free port with its own SQLite database; yields
    (api_url, prefect_home)."""
    home = tmp_path_factory.mktemp("prefect_server_home")
    with running_prefect_server(home) as api_url:
        yield api_url, home


def _cron_in_12_hours(now: dt.datetime) -> tuple[str, list[dt.datetime]]:
    """A daily cron 12 hours away (so no scheduled run fires during the test) and, in closed form,
    its next three occurrences in UTC."""
    at = (now + dt.timedelta(hours=12)).replace(second=0, microsecond=0)
    first = now.replace(hour=at.hour, minute=at.minute, second=0, microsecond=0)
    if first <= now:
        first += dt.timedelta(days=1)
    return f"{at.minute} {at.hour} * * *", [first + dt.timedelta(days=i) for i in range(3)]


def _serve_args(catalog, cron: str, name: str = DEPLOYMENT, sets: list[str] = SETS) -> list[str]:
    """`neucov schedule generate` serving deployment `name` on `cron` with the `--set`s."""
    args = [sys.executable, "-m", "neucov.flows.cli", "--catalog", str(catalog.file)]
    args += ["--data-root", str(catalog.file.parent / "data")]
    args += ["schedule", "generate", "--cron", cron, "--name", name]
    args += ["--dataset", "sim", "--sequence", "00", "--profile", "test"]
    for item in sets:
        args += ["--set", item]
    return args


def _wait_for(what: str, fn, timeout_s: float, proc=None, log: Path | None = None):
    """Call fn() until it returns something truthy; fail with the serve log otherwise."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the serve process exited ({proc.returncode}):\n{tail(log)}")
        value = fn()
        if value:
            return value
        time.sleep(1.0)
    raise AssertionError(f"{what}: not within {timeout_s:.0f} s\n" + (tail(log) if log else ""))


def _scheduled_runs(client, deployment_id):
    from prefect.client.schemas.filters import (
        DeploymentFilter,
        DeploymentFilterId,
        FlowRunFilter,
        FlowRunFilterState,
        FlowRunFilterStateType,
    )
    from prefect.client.schemas.sorting import FlowRunSort

    return client.read_flow_runs(
        deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[deployment_id])),
        flow_run_filter=FlowRunFilter(
            state=FlowRunFilterState(type=FlowRunFilterStateType(any_=["SCHEDULED"]))
        ),
        sort=FlowRunSort.EXPECTED_START_TIME_ASC,
    )


def _read_deployment(client):
    from prefect.exceptions import ObjectNotFound

    try:
        return client.read_deployment_by_name(f"{FLOW}/{DEPLOYMENT}")
    except ObjectNotFound:
        return None


def _reference_rows(catalog_for, sim_root, data_root: Path, cfg) -> dict[int, np.ndarray]:
    """The same selection computed in this process by the library, without Prefect."""
    ref = catalog_for(sim_root, data_root)
    reader = ref.open_sequence("sim", "00")
    lm = cfg.local_map
    cands = generate.candidate_frames(reader, None, lm.n_prev, lm.n_next, lm.edge_policy)
    shards, _ = generate.plan_generation({"00": cands}, cfg)
    for shard in shards:
        generate.process_shard(reader, shard, cfg, {n: ref.path(n) for n in generate.TABLES})
    con = connect({n: ref.path(n) for n in generate.TABLES})
    return {f: np.asarray(c) for f, c in con.sql("SELECT frame, cov FROM covariances").fetchall()}


def test_a_served_flow_still_validates_after_pickling_by_value(sim_root, catalog_for):
    """`flow.serve` ships the flow to each run's subprocess with cloudpickle, by value (the module
    attribute is the Flow, not its function), so the functions keep only the globals their code
    names. Parameter annotations must still resolve there (string annotations do not)."""
    import cloudpickle

    from neucov.flows.generate import generate_covariances

    shipped = cloudpickle.loads(cloudpickle.dumps(generate_covariances))
    assert shipped.fn.__code__.co_filename == "<dynamic-code>"  # by value, as the runner ships it
    catalog = catalog_for(sim_root)
    cfg = catalog.config("test", parse_overrides(SETS))
    shards, _ = generate.plan_generation({"00": [10, 11, 12]}, cfg)
    spec = RunSpec(catalog_file=str(catalog.file), config=cfg)
    params = {"shards": shards, "spec": spec}
    validated = shipped.fn.__globals__["generate_shards"].validate_parameters(params)
    assert validated["spec"].cfg == cfg and validated["shards"] == shards


@pytest.mark.services
@pytest.mark.slow
def test_scheduled_deployment_on_a_real_server_runs_and_writes_rows(
    prefect_server, sim_root, catalog_for, tmp_path
):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        ArtifactFilter,
        ArtifactFilterKey,
        FlowRunFilter,
        FlowRunFilterId,
    )
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL, temporary_settings

    api_url, home = prefect_server
    catalog = catalog_for(sim_root)
    cfg = catalog.config("test", parse_overrides(SETS))
    cron, expected_times = _cron_in_12_hours(dt.datetime.now(dt.UTC))

    log = tmp_path / "serve.log"
    env = _env(home, PREFECT_API_URL=api_url, PREFECT_RUNNER_POLL_FREQUENCY="2")
    serve = start_group(_serve_args(catalog, cron), env, REPO, log)
    try:
        with (
            temporary_settings(updates={PREFECT_API_URL: api_url}),
            get_client(sync_client=True) as client,
        ):
            dep = _wait_for(
                "deployment registered", lambda: _read_deployment(client), 120, serve, log
            )
            # The deployment as the command declared it: one active cron schedule in UTC.
            assert [(s.active, s.schedule.cron) for s in dep.schedules] == [(True, cron)]
            assert dep.schedules[0].schedule.timezone in (None, "UTC")
            assert not dep.paused
            assert dep.parameters["spec"]["profile"] == "test"
            assert dep.parameters["spec"]["catalog_file"] == str(catalog.file)
            assert dep.parameters["spec"]["overrides"] == parse_overrides(SETS)

            # The server's scheduler plans the next runs from the cron (closed form above).
            planned = _wait_for(
                "scheduled runs planned", lambda: _scheduled_runs(client, dep.id), 90, serve, log
            )
            got = [r.expected_start_time.astimezone(dt.UTC) for r in planned[:3]]
            assert got == expected_times, (cron, got)
            assert all(r.auto_scheduled for r in planned)

            # A run triggered now is picked up by the serving process and completes.
            flow_run = run_deployment(
                f"{FLOW}/{DEPLOYMENT}", timeout=RUN_TIMEOUT_S, poll_interval=2
            )
            assert flow_run.state is not None and flow_run.state.is_completed(), (
                f"{flow_run.state}\n{tail(log)}"
            )
            assert flow_run.deployment_id == dep.id
            artifacts = client.read_artifacts(
                artifact_filter=ArtifactFilter(
                    key=ArtifactFilterKey(any_=["covariance-generation"])
                ),
                flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run.id])),
            )
            n_selected = cfg.split.n_train + cfg.split.n_val + cfg.split.n_test
            assert len(artifacts) == 1 and f"| {n_selected} | 0 | 0 | 0 |" in artifacts[0].data

            # Stopping the serve process pauses the schedule and removes the planned runs.
            left = stop_tree(serve)
            assert not left, f"serve processes left behind: {sorted(left)}"
            assert serve.returncode is not None
            dep_after = client.read_deployment(dep.id)
            assert dep_after.paused
            assert _scheduled_runs(client, dep.id) == []
    finally:
        stop_tree(serve)

    # One covariance row per selected frame, from this config, and no failures.
    con = connect({n: catalog.path(n) for n in generate.TABLES})
    rows = con.sql(
        "SELECT frame, n_trials, config_hash, cov FROM covariances ORDER BY frame"
    ).fetchall()
    want = _reference_rows(catalog_for, sim_root, tmp_path / "ref", cfg)
    assert [r[0] for r in rows] == sorted(want)
    assert len(rows) == n_selected
    assert {(r[1], r[2]) for r in rows} == {(6, cfg.result_hash())}
    assert con.sql("SELECT count(*) FROM failures").fetchall() == [(0,)]
    # Bit for bit what the library computes in-process from the same seeds.
    assert all(np.array_equal(np.asarray(r[3]), want[r[0]]) for r in rows)


def _flow_runs_of(client, deployment_id) -> list:
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterId

    return client.read_flow_runs(
        deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[deployment_id]))
    )


TRIGGER_WAIT_S = 60  # event -> automation -> flow run: a few seconds on an idle machine
QUIET_WAIT_S = 25  # how long a run that wrote nothing is watched for a training run


@pytest.mark.services
@pytest.mark.slow
def test_training_is_triggered_only_by_generation_runs_that_wrote_rows(
    prefect_server, sim_root, catalog_for, tmp_path
):
    """A served generation deployment and a training deployment with the product's trigger (not
    served, so its runs stay scheduled and nothing trains): the first generation run writes the
    rows and creates one training run; a second, which finds every scan done, creates none."""
    from prefect.client.orchestration import get_client
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from neucov.flows.deployments import deployments

    api_url, home = prefect_server
    name = "generate-covariances-trigger"
    catalog = catalog_for(sim_root)
    cron, _ = _cron_in_12_hours(dt.datetime.now(dt.UTC))
    log = tmp_path / "serve.log"
    env = _env(home, PREFECT_API_URL=api_url, PREFECT_RUNNER_POLL_FREQUENCY="2")
    serve = start_group(_serve_args(catalog, cron, name=name), env, REPO, log)
    try:
        with (
            temporary_settings(updates={PREFECT_API_URL: api_url}),
            get_client(sync_client=True) as client,
        ):
            _wait_for(
                "generation deployment registered",
                lambda: _read_deployment_named(client, f"{FLOW}/{name}"),
                120,
                serve,
                log,
            )
            params = {"spec": {"catalog_file": str(catalog.file), "profile": "test"}}
            train = deployments("generate", name, cron, params, params, "sim")[1]
            train_id = train.apply()
            assert _flow_runs_of(client, train_id) == []

            first = run_deployment(f"{FLOW}/{name}", timeout=RUN_TIMEOUT_S, poll_interval=2)
            assert first.state.is_completed(), f"{first.state}\n{tail(log)}"
            t0 = time.monotonic()
            runs = _wait_for(
                "a training run after rows were written",
                lambda: _flow_runs_of(client, train_id),
                TRIGGER_WAIT_S,
                serve,
                log,
            )
            latency = time.monotonic() - t0
            assert len(runs) == 1

            second = run_deployment(f"{FLOW}/{name}", timeout=RUN_TIMEOUT_S, poll_interval=2)
            assert second.state.is_completed(), f"{second.state}\n{tail(log)}"
            # It wrote nothing: every one of the 5 selected scans was already there.
            assert "| 0 | 0 | 5 | 0 |" in _summary_artifact(client, second.id)
            time.sleep(max(QUIET_WAIT_S, 3 * latency))
            assert len(_flow_runs_of(client, train_id)) == 1, "a run that wrote nothing triggered"
    finally:
        left = stop_tree(serve)
    assert not left, f"serve processes left behind: {sorted(left)}"


def _summary_artifact(client, flow_run_id) -> str:
    from prefect.client.schemas.filters import (
        ArtifactFilter,
        ArtifactFilterKey,
        FlowRunFilter,
        FlowRunFilterId,
    )

    [artifact] = client.read_artifacts(
        artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["covariance-generation"])),
        flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])),
    )
    return artifact.data


def _read_deployment_named(client, full_name: str):
    from prefect.exceptions import ObjectNotFound

    try:
        return client.read_deployment_by_name(full_name)
    except ObjectNotFound:
        return None


@pytest.mark.services
@pytest.mark.slow
def test_schedule_train_serves_evaluation_downstream_and_removes_its_trigger_on_stop(
    prefect_server, sim_root, catalog_for, tmp_path
):
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    api_url, home = prefect_server
    catalog = catalog_for(sim_root)
    cron, _ = _cron_in_12_hours(dt.datetime.now(dt.UTC))
    args = [sys.executable, "-m", "neucov.flows.cli", "--catalog", str(catalog.file)]
    args += ["schedule", "train", "--cron", cron, "--profile", "test", "--downstream"]
    log = tmp_path / "serve.log"
    env = _env(home, PREFECT_API_URL=api_url)
    serve = start_group(args, env, REPO, log)
    try:
        with (
            temporary_settings(updates={PREFECT_API_URL: api_url}),
            get_client(sync_client=True) as client,
        ):
            evaluate = _wait_for(
                "evaluation deployment registered",
                lambda: _read_deployment_named(client, "evaluate_kalman/evaluate-kalman"),
                120,
                serve,
                log,
            )
            train = client.read_deployment_by_name("train_covariance_model/train-covariance-model")
            assert [(s.active, s.schedule.cron) for s in train.schedules] == [(True, cron)]
            owner = f"prefect.deployment.{evaluate.id}"
            [automation] = client.read_resource_related_automations(owner)
            trigger = automation.trigger
            assert trigger.expect == {"prefect.flow-run.Completed"}
            related = [dict(r.root) for r in trigger.match_related]
            assert {"prefect.resource.role": "deployment"} | {
                "prefect.resource.name": "train-covariance-model"
            } in [{k: (v[0] if isinstance(v, list) else v) for k, v in r.items()} for r in related]

            left = stop_tree(serve)
            assert not left, f"serve processes left behind: {sorted(left)}"
            assert client.read_resource_related_automations(owner) == [], tail(log)
            assert client.read_deployment(train.id).paused
        assert "removed the trigger of evaluate_kalman/evaluate-kalman" in log.read_text()
    finally:
        stop_tree(serve)


@pytest.mark.services
@pytest.mark.slow
def test_prefect_yaml_deploys_an_active_schedule_and_the_documented_pause_works(
    prefect_server, tmp_path
):
    """`prefect deploy --all` from prefect.yaml, as docs/scheduling.md gives it: the nightly
    schedule is active, the triggers are automations on the custom event and the upstream
    deployment, and the documented pause command pauses the schedule."""
    import subprocess

    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    api_url, home = prefect_server
    env = _env(home, PREFECT_API_URL=api_url)

    def prefect(*args: str) -> str:
        done = subprocess.run(
            [sys.executable, "-m", "prefect", "--no-prompt", *args],
            env=env, cwd=REPO, capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        return done.stdout

    prefect("work-pool", "create", "neucov-pool", "--type", "process", "--overwrite")
    prefect("deploy", "--all")
    with (
        temporary_settings(updates={PREFECT_API_URL: api_url}),
        get_client(sync_client=True) as client,
    ):
        gen = client.read_deployment_by_name("generate_covariances/generate-covariances")
        assert [(s.active, s.schedule.cron) for s in gen.schedules] == [(True, "0 2 * * *")]
        train = client.read_deployment_by_name("train_covariance_model/train-covariance-model")
        [automation] = client.read_resource_related_automations(f"prefect.deployment.{train.id}")
        assert automation.trigger.expect == {"neucov.generation.rows-written"}
        # The documented pause and resume: the schedule's id from `schedule ls`.
        name = "generate_covariances/generate-covariances"
        [listed] = json.loads(prefect("deployment", "schedule", "ls", name, "-o", "json"))
        assert listed["id"] == str(gen.schedules[0].id)
        prefect("deployment", "schedule", "pause", name, listed["id"])
        assert [s.active for s in client.read_deployment(gen.id).schedules] == [False]
        prefect("deployment", "schedule", "resume", name, listed["id"])
        assert [s.active for s in client.read_deployment(gen.id).schedules] == [True]
