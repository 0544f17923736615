"""The base of every configuration section (import-cheap: pydantic only).

Each section is declared once, in the room that uses it (neucov.sim.sim_config.SimConfig,
neucov.generation.localmap.LocalMapConfig, neucov.icp.engine.IcpConfig, ...); the library takes
the section object itself, and neucov.config composes the sections into the configuration tree.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class _Section(BaseModel):
    """A frozen, validated group of settings; unknown keys are an error."""

    model_config = ConfigDict(extra="forbid", frozen=True)
