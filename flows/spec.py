"""The run spec: what every flow runs on, resolved once at the entry point.

A flow takes one `RunSpec` instead of the (profile, overrides, catalog_file, data_root) quartet.
The command line (or a deployment's parameters) names a profile and overrides; the first flow
that sees the spec resolves it (`resolved()`: the catalog file made absolute, the configuration
validated) and hands the resolved spec to its subflows and tasks, which use its configuration as
it is. The spec is a pydantic model, so Prefect stores it as the run's parameters and a worker
process or machine rebuilds it from JSON.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict

from neucov.config import NeucovConfig, build_config
from neucov.flows.catalog import Catalog


class RunSpec(BaseModel):
    """What a run uses.

    catalog_file : the data catalog (None: ./data_catalog.yaml, else the shipped one).
    data_root : ``${data_root}`` of the catalog (None: $NEUCOV_DATA_ROOT or its default).
    dataset : the catalog's sequence dataset the run reads.
    profile, overrides : the configuration to resolve (a profile of the catalog and nested
        overrides, e.g. ``{"icp": {"max_iterations": 10}}``).
    config : the resolved configuration; set by `resolved()`, then used as it is.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    catalog_file: str | None = None
    data_root: str | None = None
    dataset: str = "sim"
    profile: str = "demo"
    overrides: dict[str, Any] = {}
    config: NeucovConfig | None = None

    def catalog(self) -> Catalog:
        return Catalog.load(self.catalog_file, self.data_root)

    def resolved(self) -> RunSpec:
        """This spec with its catalog file absolute and its configuration resolved (itself when
        it already is)."""
        if self.config is not None and self.catalog_file is not None:
            return self
        catalog = self.catalog()
        config = self.config or catalog.config(self.profile, self.overrides)
        return self.model_copy(update={"catalog_file": str(catalog.file), "config": config})

    @property
    def cfg(self) -> NeucovConfig:
        """The resolved configuration."""
        if self.config is None:
            raise ValueError("the run spec is not resolved: call resolved() first")
        return self.config

    def with_config(self, **sections: Any) -> RunSpec:
        """A resolved spec whose configuration has some sections replaced (e.g. a strategy list
        given on the command line)."""
        spec = self.resolved()
        values = spec.cfg.model_dump()
        for name, update in sections.items():
            values[name] = {**values[name], **update}
        # build_config: an invalid section is a one-line ConfigError naming the key and value.
        return spec.model_copy(update={"config": build_config(values)})


def run_namer(what: str, scope: Callable[[dict[str, Any]], str] | None = None) -> Callable[[], str]:
    """A flow's ``flow_run_name``: `<what> <dataset>[:<scope>] <profile>` from the run's spec
    parameter (a RunSpec, or its JSON when deployed), rather than a random adjective-animal pair;
    ``scope(parameters)`` adds e.g. the sequences."""

    def name() -> str:
        from prefect.runtime import flow_run

        parameters = flow_run.parameters
        spec = parameters.get("spec")
        spec = spec if isinstance(spec, RunSpec) else RunSpec.model_validate(spec or {})
        where = spec.dataset if scope is None else f"{spec.dataset}:{scope(parameters)}"
        return f"{what} {where} {spec.profile}"

    return name
