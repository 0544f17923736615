"""Served deployments: any stage (generation, training, the Kalman evaluation) on a cron, with
the stages after it triggered by the one before, each with a concurrency limit.

Triggers: training runs when a run of the served generation deployment wrote new covariance rows
(the event `neucov.generation.rows-written`, which the generation flow emits only then, with the
count); a run that found every scan already there triggers nothing. The evaluation runs when a
run of the served training deployment completed. Both match the upstream deployment by name, so
runs of the same flow outside it (a `neucov generate` at the command line) trigger nothing.

The triggers are Prefect automations owned by the triggered deployment. They live as long as
the serving process: `serve_deployments` deletes them when it stops (Ctrl-C or SIGTERM), as
Prefect pauses the schedules then. A process killed with SIGKILL cannot; the next serve of the
same deployments replaces them, and `prefect automation ls` / `prefect automation delete NAME`
remove them by hand.

The limit is 1 with CANCEL_NEW: a scheduled run that comes while the previous run of the same
deployment still runs is cancelled (it would work on the same shards and double the load), and
the next schedule tries again. The serving process itself runs at most one run per deployment.
"""

from __future__ import annotations

from typing import Any

from prefect import serve
from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy
from prefect.events import DeploymentEventTrigger

from neucov.flows.evaluate import evaluate_kalman
from neucov.flows.generate import ROWS_WRITTEN, generate_covariances
from neucov.flows.train import train_covariance_model

ONE_AT_A_TIME = ConcurrencyLimitConfig(
    limit=1, collision_strategy=ConcurrencyLimitStrategy.CANCEL_NEW
)

#: The stages in pipeline order: flow, default deployment name, tag, description.
STAGES = {
    "generate": (
        generate_covariances,
        "generate-covariances",
        "generation",
        "Monte Carlo ICP covariance dataset of the catalog's sequences.",
    ),
    "train": (
        train_covariance_model,
        "train-covariance-model",
        "training",
        "Train, log and register the covariance model.",
    ),
    "evaluate": (
        evaluate_kalman,
        "evaluate-kalman",
        "evaluation",
        "Kalman filter evaluation (Table 3) of the covariance strategies.",
    ),
}


def _upstream(flow_name: str, deployment: str) -> list[dict[str, str]]:
    return [
        {"prefect.resource.role": "flow", "prefect.resource.name": flow_name},
        {"prefect.resource.role": "deployment", "prefect.resource.name": deployment},
    ]


def after_rows_written(deployment: str) -> DeploymentEventTrigger:
    """Fires when a run of the generation deployment `deployment` wrote new rows."""
    return DeploymentEventTrigger(
        expect={ROWS_WRITTEN}, match_related=_upstream(generate_covariances.name, deployment)
    )


def after_completed(flow_name: str, deployment: str) -> DeploymentEventTrigger:
    """Fires when a run of the deployment `deployment` of flow `flow_name` completes."""
    return DeploymentEventTrigger(
        expect={"prefect.flow-run.Completed"}, match_related=_upstream(flow_name, deployment)
    )


def _trigger_after(stage: str, deployment: str) -> DeploymentEventTrigger:
    flow = STAGES[stage][0]
    if stage == "generate":
        return after_rows_written(deployment)
    return after_completed(flow.name, deployment)


def deployments(
    stage: str,
    name: str,
    cron: str,
    parameters: dict[str, Any],
    downstream: dict[str, Any] | None,
    dataset: str,
) -> list:
    """The deployment of `stage` named `name` on `cron` with `parameters` and, when
    `downstream` holds the later stages' parameters, each later stage triggered by the one
    before it."""
    tags = ["neucov", f"profile:{parameters['spec']['profile']}", f"dataset:{dataset}"]
    flow, _, tag, description = STAGES[stage]
    out = [
        flow.to_deployment(
            name=name,
            cron=cron,
            parameters=parameters,
            concurrency_limit=ONE_AT_A_TIME,
            tags=[*tags, tag],
            description=description,
        )
    ]
    if downstream is None:
        return out
    order = list(STAGES)
    before, before_name = stage, name
    for later in order[order.index(stage) + 1 :]:
        flow, later_name, tag, description = STAGES[later]
        out.append(
            flow.to_deployment(
                name=later_name,
                parameters=downstream,
                concurrency_limit=ONE_AT_A_TIME,
                triggers=[_trigger_after(before, before_name)],
                tags=[*tags, tag],
                description=description,
            )
        )
        before, before_name = later, later_name
    return out


def remove_triggers(deps: list) -> list[str]:
    """Delete the automations the served deployments own (their triggers); returns the
    deployments whose automations were deleted."""
    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound

    done = []
    with get_client(sync_client=True) as client:
        for dep in deps:
            if not dep.triggers:
                continue
            try:
                found = client.read_deployment_by_name(f"{dep.flow_name}/{dep.name}")
            except ObjectNotFound:
                continue
            client.delete_resource_owned_automations(f"prefect.deployment.{found.id}")
            done.append(f"{dep.flow_name}/{dep.name}")
    return done


def serve_deployments(
    stage: str,
    name: str,
    cron: str,
    parameters: dict[str, Any],
    downstream: dict[str, Any] | None,
    dataset: str,
) -> list[str]:
    """Serve the deployments until Ctrl-C or SIGTERM, then delete their triggers' automations
    (the schedules Prefect pauses itself); returns the deployments whose triggers were removed."""
    deps = deployments(stage, name, cron, parameters, downstream, dataset)
    try:
        serve(*deps, limit=len(deps))
    finally:
        removed = remove_triggers(deps)
    return removed
