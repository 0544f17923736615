"""prefect.yaml: every deployment's entrypoint imports from the installed package (no working
directory or checkout needed), its parameters validate against the flow, and each has a
concurrency limit; the triggers are valid Prefect deployment triggers."""

from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def test_deployments_load_validate_and_are_limited(tmp_path, monkeypatch):
    from prefect.client.schemas.objects import ConcurrencyLimitConfig
    from prefect.events import DeploymentEventTrigger
    from prefect.flows import load_flow_from_entrypoint

    spec = yaml.safe_load((REPO / "prefect.yaml").read_text())
    assert spec["pull"] == []  # nothing a host must set (no $NEUCOV_HOME)
    monkeypatch.chdir(tmp_path)  # not the checkout: the entrypoints are module paths
    names = set()
    for dep in spec["deployments"]:
        assert ".py:" not in dep["entrypoint"], dep["entrypoint"]
        flow = load_flow_from_entrypoint(dep["entrypoint"])
        flow.validate_parameters(dep["parameters"])
        limit = ConcurrencyLimitConfig(**dep["concurrency_limit"])
        assert limit.limit == 1 and str(limit.collision_strategy).endswith("CANCEL_NEW")
        for trigger in dep.get("triggers", []):
            parsed = DeploymentEventTrigger(**{k: v for k, v in trigger.items() if k != "type"})
            assert parsed.expect == {"prefect.flow-run.Completed"}
            upstream = parsed.match_related["prefect.resource.name"]
            upstream = upstream if isinstance(upstream, list) else [upstream]
            assert set(upstream) <= names, upstream  # a stage declared before it
        names.add(flow.name)
    assert names == {"generate_covariances", "train_covariance_model", "evaluate_kalman"}
