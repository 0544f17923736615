"""The data catalog: named datasets (inputs, tables, models, tracking) and parameter profiles.

Modelled on a Kedro catalog. `Catalog.load()` finds data_catalog.yaml (an explicit path, else
$NEUCOV_CATALOG, else ./data_catalog.yaml, else the one shipped beside the package), interpolates
``${data_root}`` and ``${env:NAME,default}``, and answers by name: `path("covariances")`,
`open_sequence("sim", "00")`, `config("demo")`, `tracking_uri`.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from neucov.config import NeucovConfig, build_config, deep_update
from neucov.errors import ConfigError

_VAR = re.compile(r"\$\{([^${}]+)\}")
_PACKAGE_DIR = Path(__file__).resolve().parent
# In the checkout flows/data_catalog.yaml is a link to the top-level file; a wheel holds a copy.
_SHIPPED = _PACKAGE_DIR / "data_catalog.yaml"

DATASET_TYPES = {
    "kitti_odometry",
    "delta_table",
    "parquet_table",  # the name of earlier releases; read as a delta_table
    "folder",
    "mlflow_tracking",
    "mlflow_model",
    "prefect_settings",
}


@dataclass(frozen=True)
class CatalogEntry:
    """One named dataset. `options` holds the type-specific keys (path, uri, sequences, ...)."""

    name: str
    type: str
    description: str = ""
    options: dict[str, Any] = field(default_factory=dict)

    def get(self, key: str, default: Any = None) -> Any:
        value = self.options.get(key, default)
        return default if value == "" else value


def _interpolate(value: Any, variables: dict[str, str]) -> Any:
    if isinstance(value, dict):
        return {k: _interpolate(v, variables) for k, v in value.items()}
    if isinstance(value, list):
        return [_interpolate(v, variables) for v in value]
    if not isinstance(value, str):
        return value

    def repl(match: re.Match[str]) -> str:
        expr = match.group(1).strip()
        if expr.startswith("env:"):
            name, _, default = expr[4:].partition(",")
            return os.environ.get(name.strip(), default.strip())
        if expr in variables:
            return variables[expr]
        raise ConfigError(f"data catalog: unknown variable ${{{expr}}} in {value!r}")

    # Innermost first, so ${env:A,${data_root}/x} works.
    previous = None
    while previous != value:
        previous, value = value, _VAR.sub(repl, value)
    return value


class Catalog:
    """Named datasets and parameter profiles read from a data_catalog.yaml."""

    data_root: str | None = None
    sql_settings: dict[str, Any] = {}

    def __init__(self, path: Path, entries: dict[str, CatalogEntry], profiles: dict[str, Any]):
        self.file = path
        self.entries = entries
        self.profiles = profiles

    @classmethod
    def load(cls, path: str | Path | None = None, data_root: str | Path | None = None) -> Catalog:
        path = Path(path or os.environ.get("NEUCOV_CATALOG") or _default_catalog_path())
        if not path.is_file():
            raise ConfigError(f"data catalog not found: {path}")
        raw = _read_yaml(path)
        base = path.resolve().parent
        root = data_root or os.environ.get("NEUCOV_DATA_ROOT") or _default_data_root(base)
        data_root_s = str(root) if _is_url(root) else str(Path(root).resolve())
        tables_root = os.environ.get("NEUCOV_TABLES_ROOT") or f"{data_root_s}/tables"
        variables = {"data_root": data_root_s, "tables_root": tables_root.rstrip("/")}
        entries: dict[str, CatalogEntry] = {}
        datasets = raw.get("datasets") or {}
        if not isinstance(datasets, dict):
            raise ConfigError(
                f"{path}: `datasets` must be a mapping of names to entries, "
                f"got {type(datasets).__name__}"
            )
        for name, spec in datasets.items():
            if not isinstance(spec, dict):
                raise ConfigError(
                    f"{path}: dataset {name!r} is {spec!r} ({type(spec).__name__}); an entry is a "
                    f"mapping with a type, e.g. `{name}: {{type: kitti_odometry, path: ...}}`"
                )
            spec = _interpolate(dict(spec), variables)
            kind = spec.pop("type", None)
            if kind not in DATASET_TYPES:
                raise ConfigError(
                    f"{path}: dataset {name!r} has type {kind!r}; expected one of "
                    f"{sorted(DATASET_TYPES)}"
                )
            if kind == "parquet_table":
                kind = "delta_table"
            _check_entry_types(path, name, spec)
            for key in ("path", "artifact_location", "oxts_root"):
                if spec.get(key) and not _is_url(spec[key]):
                    p = Path(spec[key]).expanduser()
                    spec[key] = str(p if p.is_absolute() else (base / p).resolve())
            entries[name] = CatalogEntry(name, kind, spec.pop("description", ""), spec)
        profiles = raw.get("profiles") or {}
        if not isinstance(profiles, dict):
            raise ConfigError(f"{path}: `profiles` must be a mapping of names to parameters")
        for name, values in profiles.items():
            if not isinstance(values, dict):
                raise ConfigError(
                    f"{path}: profile {name!r} is {values!r} ({type(values).__name__}); a profile "
                    f"is a mapping of sections, e.g. `{name}: {{perturbation: {{n_trials: 50}}}}`"
                )
        catalog = cls(path, entries, profiles)
        catalog.data_root = data_root_s
        # `neucov sql`'s limits (neucov.sql.SqlLimits: timeout_s, memory_limit, temp_directory).
        catalog.sql_settings = _interpolate(dict(raw.get("sql") or {}), variables)
        return catalog

    # -- datasets ---------------------------------------------------------------------------

    def entry(self, name: str) -> CatalogEntry:
        try:
            return self.entries[name]
        except KeyError:
            raise ConfigError(
                f"{self.file}: no dataset named {name!r}{_did_you_mean(name, self.entries)}; "
                f"known: {sorted(self.entries)}"
            ) from None

    def path(self, name: str) -> Path:
        entry = self.entry(name)
        if not entry.get("path"):
            raise ConfigError(f"{self.file}: dataset {name!r} ({entry.type}) has no path")
        return Path(entry.get("path"))

    def table_uri(self, name: str) -> str:
        """Where a table lives: an absolute local path or an object-store URL (s3://...)."""
        entry = self.entry(name)
        if entry.type != "delta_table":
            raise ConfigError(f"{self.file}: dataset {name!r} is a {entry.type}, not a table")
        if not entry.get("path"):
            raise ConfigError(f"{self.file}: table {name!r} has no path")
        return str(entry.get("path"))

    def tables(self) -> dict[str, str]:
        """Where the catalog's tables that neucov knows the schema of live, by name."""
        from neucov.tables import SCHEMAS

        return {
            n: self.table_uri(n)
            for n, e in self.entries.items()
            if e.type == "delta_table" and n in SCHEMAS
        }

    def store(self, version: int | None = None):
        """The covariance store over the catalog's tables (`neucov.store`)."""
        from neucov.store import CovarianceStore

        return CovarianceStore(self.tables(), version)

    def sequence_datasets(self) -> list[str]:
        return [n for n, e in self.entries.items() if e.type == "kitti_odometry"]

    def require_sequences(self, name: str, wanted: list[str] | None = None) -> list[str]:
        """The sequences to process (`wanted`, default all), checked against the disk: a clear
        error when the dataset's folder is missing, holds no sequence, or lacks one asked for."""
        if self.entry(name).type != "kitti_odometry":
            raise ConfigError(
                f"{self.file}: dataset {name!r} is a {self.entry(name).type}, not a sequence "
                f"dataset; sequence datasets: {', '.join(self.sequence_datasets())}"
            )
        root = self.path(name)
        if not root.is_dir():
            raise ConfigError(
                f"{self.file}: dataset {name!r}: folder {root} does not exist (set its path, or "
                "the environment variable it names)"
            )
        available = self.sequences(name)
        if not available:
            raise ConfigError(
                f"{self.file}: dataset {name!r}: no sequence under {root / 'sequences'} "
                "(expected sequences/XX/velodyne/*.bin and poses/XX.txt)"
            )
        from neucov.datasets.reader import check_sequence_name

        wanted = [check_sequence_name(s) for s in wanted] if wanted else wanted
        missing = [s for s in wanted or [] if s not in available]
        if missing:
            raise ConfigError(
                f"dataset {name!r} ({root}): no sequence {', '.join(missing)}; "
                f"available: {', '.join(available)}"
            )
        return list(wanted or available)

    def sequences(self, name: str) -> list[str]:
        """Sequences of a dataset: those the catalog lists, else those present on disk."""
        from neucov.datasets.reader import SEQUENCE_NAME

        entry = self.entry(name)
        listed = [str(s) for s in entry.get("sequences") or []]
        # A folder whose name is not a sequence name (00.bak, "old run") is not a sequence.
        on_disk = sorted(
            p.name
            for p in (self.path(name) / "sequences").glob("*")
            if p.is_dir() and SEQUENCE_NAME.fullmatch(p.name)
        )
        return [s for s in listed if s in on_disk] or on_disk

    def open_sequence(self, name: str, sequence: str):
        """A SequenceReader for one sequence of a kitti_odometry dataset."""
        from neucov.datasets import open_sequence
        from neucov.datasets.reader import check_sequence_name

        sequence = check_sequence_name(sequence)
        entry = self.entry(name)
        if entry.type != "kitti_odometry":
            raise ConfigError(f"dataset {name!r} is a {entry.type}, not a sequence dataset")
        kwargs = {"oxts_root": entry.get("oxts_root")} if entry.get("oxts_root") else {}
        return open_sequence(entry.get("reader", entry.type), self.path(name), sequence, **kwargs)

    @property
    def tracking_uri(self) -> str:
        return str(self.entry("tracking").get("uri"))

    @property
    def artifact_location(self) -> str | None:
        """Where new experiments keep artifacts: the catalog's folder for a local (SQLite) store;
        None for a tracking server, whose own artifact store (--artifacts-destination) decides."""
        if self.tracking_uri.startswith(("http://", "https://")):
            return None
        return self.entry("tracking").get("artifact_location")

    # -- parameters -------------------------------------------------------------------------

    def config(
        self, profile: str = "paper", overrides: dict[str, Any] | None = None
    ) -> NeucovConfig:
        """The validated configuration of a profile, with optional nested overrides."""
        if profile not in self.profiles:
            raise ConfigError(
                f"{self.file}: no profile named {profile!r}{_did_you_mean(profile, self.profiles)}"
                f"; known: {sorted(self.profiles)}"
            )
        values = deep_update(dict(self.profiles[profile]), overrides or {})
        values["profile"] = profile
        return build_config(values)


def _did_you_mean(name: str, known) -> str:
    import difflib

    close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _is_url(value: object) -> bool:
    return "://" in str(value)


#: Keys of a dataset entry whose value must be a string (paths, URIs, names) or a list.
_STRING_KEYS = (
    "path",
    "uri",
    "artifact_location",
    "oxts_root",
    "reader",
    "name",
    "alias",
    "api_url",
    "work_pool",
    "description",
)
_LIST_KEYS = ("sequences", "partitioning")


def _check_entry_types(path: Path, name: str, spec: dict[str, Any]) -> None:
    """ConfigError naming the file, dataset and key for a value of the wrong type (a number
    where a path goes, a string where a list goes)."""
    for key in _STRING_KEYS:
        value = spec.get(key)
        if value is not None and not isinstance(value, str):
            raise ConfigError(
                f"{path}: dataset {name!r}: {key} is {value!r} ({type(value).__name__}), "
                "expected a string"
            )
    for key in _LIST_KEYS:
        value = spec.get(key)
        if value is not None and not (
            isinstance(value, list) and all(isinstance(v, (str, int)) for v in value)
        ):
            raise ConfigError(
                f"{path}: dataset {name!r}: {key} is {value!r}, expected a list of names, "
                'e.g. ["00", "01"]'
            )


def _read_yaml(path: Path) -> dict[str, Any]:
    """The catalog's YAML as a mapping; syntax errors name the file, line and column."""
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not a text file ({exc.reason} at byte {exc.start}); a catalog is YAML"
        ) from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the catalog ({exc.strerror})") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}:" if mark else ""
        problem = " ".join((getattr(exc, "problem", None) or str(exc)).split())
        hint = " (YAML does not allow tabs for indentation)" if "\t" in text else ""
        raise ConfigError(f"{path}:{where or ''} invalid YAML: {problem}{hint}") from None
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping with `datasets` and `profiles`")
    return raw


def _default_data_root(catalog_dir: Path) -> Path:
    """`data` beside the catalog in a checkout; in the working directory for the catalog
    shipped inside an installed package (site-packages is no place for data)."""
    if catalog_dir == _PACKAGE_DIR:
        return Path.cwd() / "data"
    return catalog_dir / "data"


def _default_catalog_path() -> Path:
    local = Path.cwd() / "data_catalog.yaml"
    return local if local.is_file() else _SHIPPED
