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


#: The smallest voxel, radius or distance accepted, metres: below a millimetre a voxel grid over a
#: 100 m scan has more than 1e15 cells (Open3D's index overflows) and correspondences vanish.
MIN_LENGTH_M = 1e-3
#: The most trials per frame: the trials of one frame are held in memory together (about 1 kB
#: each with their rows); the paper uses 1000.
MAX_TRIALS = 1_000_000

_BOUND_WHY = {
    "local_map.map_voxel_m": f"must be >= {MIN_LENGTH_M:g} m (a finer grid overflows)",
    "local_map.scan_voxel_m": f"must be >= {MIN_LENGTH_M:g} m (a finer grid overflows)",
    "local_map.normal_radius_m": f"must be >= {MIN_LENGTH_M:g} m (no neighbours for normals)",
    "model.scan_voxel_m": f"must be >= {MIN_LENGTH_M:g} m (a finer grid overflows)",
    "icp.max_correspondence_m": f"must be >= {MIN_LENGTH_M:g} m (no correspondence is found)",
    "local_map.n_prev + n_next": "must be >= 1: a local map needs at least one other scan",
    "perturbation.n_trials": f"must be <= {MAX_TRIALS:,} (a frame's trials are held in memory)",
    "split.seed": "must be >= 0 (numpy refuses negative seeds)",
    "train.seed": "must be >= 0 (numpy refuses negative seeds)",
    "kalman.seeds": "every seed must be >= 0 (numpy refuses negative seeds)",
}


class GenerationConfig(_Section):
    """How the dataset job runs (does not change results, so not hashed: the tables end with
    the same rows whatever the shard size, runner or retries)."""

    shard_size: int = Field(8, ge=1)
    task_runner: Literal["threads", "processes", "dask", "ray", "sequential"] = "processes"
    # A bound, not a tuning: 10,000 worker processes would exhaust the machine before any work.
    max_workers: int = Field(2, ge=1, le=1024)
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
    # One frame still running after this becomes a failures row (stage, FrameTimeoutError, seconds)
    # and the shard goes on: a scan on a stalled mount or a pathological ICP problem does not
    # hold the run. Every runner. None: automatic, 120 s + 2 s per trial and map draw
    # (neucov.generation.deadline: five times the slowest measured Open3D trial).
    frame_timeout_s: float | None = Field(None, gt=0)


class NeucovConfig(_Section):
    """Root of the configuration tree."""

    profile: str = "default"
    # Seeds enter numpy's SeedSequence, which refuses negative entropy: every frame would fail.
    seed: int = Field(0, ge=0)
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

    @model_validator(mode="after")
    def _every_frame_can_succeed(self) -> NeucovConfig:
        """Settings that would make every frame fail (or exhaust memory) are refused here, before
        any work, with the field's dotted name."""
        for name, value in self._bounds_violated():
            raise ValueError(f"{name} = {value!r}: {_BOUND_WHY[name]}")
        return self

    def _bounds_violated(self) -> list[tuple[str, Any]]:
        lm, pt, icp = self.local_map, self.perturbation, self.icp
        checks = [
            ("local_map.map_voxel_m", lm.map_voxel_m, lm.map_voxel_m >= MIN_LENGTH_M),
            ("local_map.scan_voxel_m", lm.scan_voxel_m, lm.scan_voxel_m >= MIN_LENGTH_M),
            ("local_map.normal_radius_m", lm.normal_radius_m, lm.normal_radius_m >= MIN_LENGTH_M),
            (
                "model.scan_voxel_m",
                self.model.scan_voxel_m,
                self.model.scan_voxel_m >= MIN_LENGTH_M,
            ),
            (
                "icp.max_correspondence_m",
                icp.max_correspondence_m,
                icp.max_correspondence_m >= MIN_LENGTH_M,
            ),
            ("local_map.n_prev + n_next", lm.n_prev + lm.n_next, lm.n_prev + lm.n_next >= 1),
            ("perturbation.n_trials", pt.n_trials, pt.n_trials <= MAX_TRIALS),
            ("split.seed", self.split.seed, self.split.seed >= 0),
            ("train.seed", self.train.seed, self.train.seed >= 0),
            ("kalman.seeds", self.kalman.seeds, all(s >= 0 for s in self.kalman.seeds)),
        ]
        return [(name, value) for name, value, ok in checks if not ok]

    def result_hash(self) -> str:
        """16 hex digits over the parameters that change a covariance row (engine excluded: the
        engine is its own column so two engines' rows for the same settings can be compared).

        The split settings are in: they decide the row's `split` column, so rows of one hash
        always come from one split plan."""
        relevant = {
            "seed": self.seed,
            # One map draw is how every row was made before the field existed: its hash stays
            # (and likewise without rerender_noise or grid shifts).
            "local_map": self.local_map.model_dump(
                mode="json",
                exclude={
                    name
                    for name, default in (
                        ("map_draws", 1),
                        ("rerender_noise", False),
                        ("grid_shifts", 0),
                    )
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
    """["icp.max_iterations=10", "perturbation.n_trials=50"] -> nested dict of YAML values.

    Raises
    ------
    ConfigError : one line naming the override: no "=", an empty key part, a value that is not
        YAML, or a key set both as a value and as a section (``perturbation=1`` and
        ``perturbation.n_trials=5``).
    """
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. icp.max_iterations=10")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(p.strip() for p in parts):
            raise ConfigError(f"--set {item!r}: empty part in the key {key!r}")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            problem = getattr(exc, "problem", None) or type(exc).__name__
            raise ConfigError(
                f"--set {item!r}: the value {raw!r} of {key.strip()} is not valid YAML "
                f"({problem}); quote a string, close a list: [1, 2]"
            ) from None
        node = out
        for i, part in enumerate(parts[:-1]):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(
                    f"--set {item!r}: {'.'.join(parts[: i + 1])} is set to {node!r} by another "
                    "--set, so it has no keys"
                )
        if isinstance(node.get(parts[-1]), dict) and not isinstance(value, dict):
            raise ConfigError(
                f"--set {item!r}: {key.strip()} is a section that other --set values fill in"
            )
        node[parts[-1]] = value
    return out


def _known_keys(loc: tuple) -> list[str]:
    """The field names of the section at `loc` of the tree (empty when it is not a section)."""
    from pydantic import BaseModel

    model: type[BaseModel] | None = NeucovConfig
    for part in loc:
        field = model.model_fields.get(str(part)) if model else None
        annotation = getattr(field, "annotation", None)
        model = (
            annotation
            if isinstance(annotation, type) and issubclass(annotation, BaseModel)
            else None
        )
        if model is None:
            return []
    return list(model.model_fields)


def _describe(err: dict) -> str:
    import difflib

    loc = tuple(err["loc"])
    name = ".".join(str(p) for p in loc)
    if err["type"] == "extra_forbidden":
        known = _known_keys(loc[:-1])
        close = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.6)
        prefix = ".".join(str(p) for p in loc[:-1])
        hint = (
            f"did you mean {(prefix + '.' if prefix else '') + close[0]}?"
            if close
            else f"known keys: {', '.join(known)}"
        )
        return f"{name}: unknown key (got {err.get('input')!r}); {hint}"
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "value_error":  # a validator's own message: it names the value
        return msg if not loc or msg.startswith(name) else f"{name}: {msg}"
    return f"{name}: {msg} (got {err.get('input')!r})"


def build_config(values: dict[str, Any]) -> NeucovConfig:
    """Validate a nested dict; an invalid value is rejected with the dotted name of its field."""
    from pydantic import ValidationError

    try:
        return NeucovConfig.model_validate(values)
    except ValidationError as exc:
        # One line (the CLI prints it as it is): each problem with its dotted key and value.
        problems = [_describe(err) for err in exc.errors()]
        raise ConfigError("invalid configuration: " + "; ".join(problems)) from None
