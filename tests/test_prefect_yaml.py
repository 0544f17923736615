"""prefect.yaml: every deployment's entrypoint imports from the installed package (no working
directory or checkout needed), its parameters validate against the flow, and each has a
concurrency limit; the triggers are valid Prefect deployment triggers."""

from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]


def _one(value):
    return value if isinstance(value, str) else value[0] if len(value) == 1 else tuple(value)


def test_deployments_load_validate_and_are_limited(tmp_path, monkeypatch):
    from prefect.client.schemas.objects import ConcurrencyLimitConfig
    from prefect.events import DeploymentEventTrigger
    from prefect.flows import load_flow_from_entrypoint

    spec = yaml.safe_load((REPO / "prefect.yaml").read_text())
    assert spec["pull"] == []  # nothing a host must set (no $NEUCOV_HOME)
    monkeypatch.chdir(tmp_path)  # not the checkout: the entrypoints are module paths
    names, upstream = set(), None
    for dep in spec["deployments"]:
        assert ".py:" not in dep["entrypoint"], dep["entrypoint"]
        flow = load_flow_from_entrypoint(dep["entrypoint"])
        flow.validate_parameters(dep["parameters"])
        limit = ConcurrencyLimitConfig(**dep["concurrency_limit"])
        assert limit.limit == 1 and str(limit.collision_strategy).endswith("CANCEL_NEW")
        for trigger in dep.get("triggers", []):
            parsed = DeploymentEventTrigger(**{k: v for k, v in trigger.items() if k != "type"})
            related = {
                _one(r["prefect.resource.role"]): _one(r["prefect.resource.name"])
                for r in parsed.match_related
            }
            # The stage declared just before, by flow and by its deployment in this file.
            assert (related["flow"], related["deployment"]) == upstream, related
            first = names == {"generate_covariances"}
            want = "neucov.generation.rows-written" if first else "prefect.flow-run.Completed"
            assert parsed.expect == {want}
        for schedule in dep.get("schedules", []):
            assert schedule["active"] is True and schedule["timezone"] == "UTC"
        upstream = (flow.name, dep["name"])
        names.add(flow.name)
    assert names == {"generate_covariances", "train_covariance_model", "evaluate_kalman"}
