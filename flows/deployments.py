"""Served deployments: generation on a cron, training and the Kalman evaluation triggered when
the stage before them completes, each with a concurrency limit.

The limit is 1 with CANCEL_NEW: a scheduled run that comes while the previous run of the same
deployment still runs is cancelled (it would work on the same shards and double the load), and
the next schedule tries again. The serving process itself runs at most one run per deployment.
"""

from typing import Any

from prefect import serve
from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy
from prefect.events import DeploymentEventTrigger

from neucov.flows.evaluate import evaluate_kalman
from neucov.flows.generate import generate_covariances
from neucov.flows.train import train_covariance_model

ONE_AT_A_TIME = ConcurrencyLimitConfig(
    limit=1, collision_strategy=ConcurrencyLimitStrategy.CANCEL_NEW
)


def after(flow_name: str) -> DeploymentEventTrigger:
    """A trigger that fires when a run of the flow `flow_name` completes."""
    return DeploymentEventTrigger(
        expect={"prefect.flow-run.Completed"},
        match_related={"prefect.resource.role": "flow", "prefect.resource.name": flow_name},
    )


def deployments(
    name: str,
    cron: str,
    generation: dict[str, Any],
    downstream: dict[str, Any] | None,
    dataset: str,
) -> list:
    tags = ["neucov", f"profile:{generation['spec']['profile']}", f"dataset:{dataset}"]
    out = [
        generate_covariances.to_deployment(
            name=name,
            cron=cron,
            parameters=generation,
            concurrency_limit=ONE_AT_A_TIME,
            tags=[*tags, "generation"],
            description="Monte Carlo ICP covariance dataset of the catalog's sequences.",
        )
    ]
    if downstream is not None:
        out.append(
            train_covariance_model.to_deployment(
                name="train-covariance-model",
                parameters=downstream,
                concurrency_limit=ONE_AT_A_TIME,
                triggers=[after("generate_covariances")],
                tags=[*tags, "training"],
            )
        )
        out.append(
            evaluate_kalman.to_deployment(
                name="evaluate-kalman",
                parameters=downstream,
                concurrency_limit=ONE_AT_A_TIME,
                triggers=[after("train_covariance_model")],
                tags=[*tags, "evaluation"],
            )
        )
    return out


def serve_deployments(
    name: str,
    cron: str,
    generation: dict[str, Any],
    downstream: dict[str, Any] | None,
    dataset: str,
) -> None:
    deps = deployments(name, cron, generation, downstream, dataset)
    serve(*deps, limit=len(deps))
