"""The one configuration tree of neucov (pydantic, extra="forbid").

Profiles live in data_catalog.yaml under ``profiles:``; `flows.catalog.Catalog.config(profile,
overrides)` reads one and `build_config` here validates it (the library never reads the
catalog). Each section is declared once, in the room that uses it, and the library takes the
section itself (`simulate_sequence(root, sequence, cfg.sim)`, an ICP engine built from
`cfg.icp`, ...); this module composes the sections into `NeucovConfig` and re-exports them.
`result_hash()` hashes exactly the parameters that change a result, so a covariance row records
which settings produced it.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Literal

from pydantic import Field, model_validator

from neucov.errors import ConfigError
from neucov.generation.localmap import LocalMapConfig
from neucov.generation.perturb import PerturbationConfig
from neucov.generation.splits import SplitConfig
from neucov.icp.engine import IcpConfig
from neucov.kalman.kalman_config import KalmanConfig
from neucov.learning.train_config import ModelConfig, TrainConfig
from neucov.sections import _Section
from neucov.sim.sim_config import SimConfig

__all__ = [
    "ConfigError",
    "GenerationConfig",
    "IcpConfig",
    "KalmanConfig",
    "LocalMapConfig",
    "ModelConfig",
    "NeucovConfig",
    "PerturbationConfig",
    "SimConfig",
    "SplitConfig",
    "TrainConfig",
    "build_config",
    "deep_update",
    "parse_overrides",
    "stable_hash",
]


class GenerationConfig(_Section):
    """How the dataset job runs (does not change results, so not hashed: the tables end with
    the same rows whatever the shard size, runner or retries)."""

    shard_size: int = Field(8, ge=1)
    task_runner: Literal["threads", "processes", "dask", "ray", "sequential"] = "processes"
    max_workers: int = Field(2, ge=1)
    dask_address: str | None = None
    ray_address: str | None = None
    retries: int = Field(2, ge=0)
    retry_delay_s: float = Field(2.0, ge=0)
    icp_threads: int = Field(1, ge=1)
    store_trials: bool = True
    # A shard task still running after this is failed (and retried): a hung worker does not
    # hold a deployment's concurrency slot for ever. The paper's 1000 trials take 3-6 min per
    # scan per core, so the default covers 16-scan shards with room to spare. Enforced by
    # Prefect for the process and Ray runners only (a worker thread cannot be interrupted).
    shard_timeout_s: float = Field(4 * 3600.0, gt=0)


class NeucovConfig(_Section):
    """Root of the configuration tree."""

    profile: str = "default"
    seed: int = 0
    sim: SimConfig = SimConfig()
    local_map: LocalMapConfig = LocalMapConfig()
    perturbation: PerturbationConfig = PerturbationConfig()
    icp: IcpConfig = IcpConfig()
    split: SplitConfig = SplitConfig()
    generation: GenerationConfig = GenerationConfig()
    kalman: KalmanConfig = KalmanConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()

    @model_validator(mode="after")
    def _a_trial_per_map_draw(self) -> NeucovConfig:
        if self.local_map.map_draws > self.perturbation.n_trials:
            raise ValueError(
                f"local_map.map_draws {self.local_map.map_draws} > perturbation.n_trials "
                f"{self.perturbation.n_trials}: every map draw needs at least one trial"
            )
        return self

    def result_hash(self) -> str:
        """16 hex digits over the parameters that change a covariance row (engine excluded: the
        engine is its own column so two engines' rows for the same settings can be compared).

        The split settings are in: they decide the row's `split` column, so rows of one hash
        always come from one split plan."""
        relevant = {
            "seed": self.seed,
            # One map draw is how every row was made before the field existed: its hash stays
            # (and likewise without rerender_noise).
            "local_map": self.local_map.model_dump(
                mode="json",
                exclude={
                    name
                    for name, default in (("map_draws", 1), ("rerender_noise", False))
                    if getattr(self.local_map, name) == default
                },
            ),
            "perturbation": self.perturbation.model_dump(mode="json"),
            # Rows made before coarse_stride existed ran without it: their hash stays.
            "icp": self.icp.model_dump(
                mode="json",
                exclude={"engine", "coarse_stride"} if self.icp.coarse_stride == 0 else {"engine"},
            ),
            "split": self.split.model_dump(mode="json"),
        }
        return stable_hash(relevant)

    def to_json(self) -> str:
        return self.model_dump_json()


def stable_hash(obj: Any) -> str:
    """Hash of a JSON-serialisable object, independent of key order and of the Python process."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def deep_update(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_update(out[key], value)
        else:
            out[key] = value
    return out


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """["icp.max_iterations=10", "perturbation.n_trials=50"] -> nested dict of YAML values."""
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. icp.max_iterations=10")
        key, raw = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def build_config(values: dict[str, Any]) -> NeucovConfig:
    """Validate a nested dict; an invalid value is rejected with the dotted name of its field."""
    from pydantic import ValidationError

    try:
        return NeucovConfig.model_validate(values)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            lines.append(f"{loc}: {err['msg']} (got {err.get('input')!r})")
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(lines)) from None
