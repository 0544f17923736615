"""The Parquet tables of neucov: schemas, atomic writes, and what a re-run may skip.

Every table is a hive-partitioned dataset ``<root>/sequence=XX/<file>.parquet``; the partition
column lives in the folder name, not in the file. A file is written under a temporary name in the
same folder and renamed when complete, so a reader (or a killed job) never sees half a file. One
file per shard and config hash: concurrent jobs never write the same file. The configuration that
produced a file is stored as JSON in its key-value metadata under ``neucov.config``.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from neucov.errors import DataError


def _fixed(n: int) -> pa.DataType:
    return pa.list_(pa.float64(), n)


_TS = pa.timestamp("us", tz="UTC")

SCHEMAS: dict[str, pa.Schema] = {
    "covariances": pa.schema(
        [
            ("frame", pa.int32()),
            ("split", pa.string()),
            ("n_trials", pa.int32()),
            ("cov", _fixed(36)),
            ("mean", _fixed(6)),
            ("cov_centered", _fixed(36)),
            ("cov_hessian", _fixed(36)),
            ("cov_censi", _fixed(36)),
            ("regime", pa.string()),
            ("cov_converged", _fixed(36)),
            ("n_converged", pa.int32()),
            ("p_wrong_minimum", pa.float64()),
            ("n_scan_points", pa.int32()),
            ("n_map_points", pa.int32()),
            ("n_map_scans", pa.int32()),
            ("edge_policy", pa.string()),
            ("partial_map", pa.bool_()),
            ("frac_off", pa.float64()),
            ("mean_fitness", pa.float64()),
            ("mean_inlier_rmse", pa.float64()),
            ("mean_iterations", pa.float64()),
            ("engine", pa.string()),
            ("config_hash", pa.string()),
            ("seconds", pa.float64()),
            ("created_at", _TS),
        ]
    ),
    "trials": pa.schema(
        [
            ("frame", pa.int32()),
            ("trial", pa.int32()),
            ("xi_init", _fixed(6)),
            ("xi_err", _fixed(6)),
            ("fitness", pa.float64()),
            ("inlier_rmse", pa.float64()),
            ("iterations", pa.int32()),
            ("engine", pa.string()),
            ("config_hash", pa.string()),
        ]
    ),
    "failures": pa.schema(
        [
            ("frame", pa.int32()),
            ("stage", pa.string()),
            ("error", pa.string()),
            ("message", pa.string()),
            ("engine", pa.string()),
            ("config_hash", pa.string()),
            ("created_at", _TS),
        ]
    ),
    "predictions": pa.schema(
        [
            ("frame", pa.int32()),
            ("split", pa.string()),
            ("cov", _fixed(36)),
            ("model_uri", pa.string()),
            ("model_name", pa.string()),
            ("created_at", _TS),
        ]
    ),
    "kf_results": pa.schema(
        [
            ("strategy", pa.string()),
            ("ade_m", pa.float64()),
            ("fde_m", pa.float64()),
            ("nees_mean", pa.float64()),
            ("nees_lower", pa.float64()),
            ("nees_upper", pa.float64()),
            ("nees_frac_inside", pa.float64()),
            ("nis_mean", pa.float64()),
            ("nis_lower", pa.float64()),
            ("nis_upper", pa.float64()),
            ("n_frames", pa.int32()),
            ("n_measured", pa.int32()),
            ("imu_source", pa.string()),
            ("extrinsic_source", pa.string()),
            ("measurement_mode", pa.string()),
            ("skipped_reason", pa.string()),
            ("model_uri", pa.string()),
            ("config_hash", pa.string()),
            ("created_at", _TS),
            ("seed", pa.int32()),
            ("regime", pa.string()),
            ("n_runs", pa.int32()),
            ("ade_mean_runs_m", pa.float64()),
            ("ade_ci95_low_m", pa.float64()),
            ("ade_ci95_high_m", pa.float64()),
        ]
    ),
}

#: Columns that hold fixed-size arrays, with their lengths: DuckDB views cast them back.
ARRAY_COLUMNS: dict[str, dict[str, int]] = {
    name: {f.name: f.type.list_size for f in schema if pa.types.is_fixed_size_list(f.type)}
    for name, schema in SCHEMAS.items()
}


def to_table(name: str, rows: Sequence[dict[str, Any]]) -> pa.Table:
    """Rows (dicts, numpy arrays allowed for list columns) to a table with the named schema.

    Raises DataError naming the column when a row does not fit (missing column, wrong length).
    """
    schema = SCHEMAS[name]
    columns: dict[str, list[Any]] = {f.name: [] for f in schema}
    for i, row in enumerate(rows):
        missing = set(columns) - set(row)
        if missing:
            raise DataError(f"table {name}: row {i} lacks columns {sorted(missing)}")
        for f in schema:
            value = row[f.name]
            if pa.types.is_fixed_size_list(f.type):
                value = np.asarray(value, dtype=np.float64).reshape(-1)
                if value.size != f.type.list_size:
                    raise DataError(
                        f"table {name}: row {i} column {f.name} has {value.size} values, "
                        f"expected {f.type.list_size}"
                    )
                value = value.tolist()
            columns[f.name].append(value)
    return pa.table({f.name: pa.array(columns[f.name], type=f.type) for f in schema}, schema=schema)


def partition_dir(root: Path, sequence: str) -> Path:
    return Path(root) / f"sequence={sequence}"


def write_partition_file(
    root: Path, sequence: str, file_stem: str, table: pa.Table, metadata: dict[str, Any]
) -> Path:
    """Write one Parquet file atomically into ``root/sequence=XX/<file_stem>.parquet``."""
    folder = partition_dir(root, sequence)
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"{file_stem}.parquet"
    tmp = folder / f".{file_stem}.{uuid.uuid4().hex[:8]}.tmp"
    meta = dict(table.schema.metadata or {})
    meta.update({f"neucov.{k}".encode(): json.dumps(v).encode() for k, v in metadata.items()})
    try:
        pq.write_table(table.replace_schema_metadata(meta), tmp)
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            tmp.unlink()
    return final


def partition_files(root: Path, sequence: str | None = None) -> list[Path]:
    """Complete files of a table (temporary files start with a dot and are never listed)."""
    root = Path(root)
    pattern = f"sequence={sequence}/*.parquet" if sequence else "sequence=*/*.parquet"
    return sorted(p for p in root.glob(pattern) if not p.name.startswith("."))


def file_metadata(path: Path) -> dict[str, Any]:
    """The neucov.* key-value metadata of a file, decoded from JSON."""
    meta = pq.read_schema(path).metadata or {}
    return {
        k.decode()[len("neucov.") :]: json.loads(v)
        for k, v in meta.items()
        if k.decode().startswith("neucov.")
    }


def read_rows(root: Path, sequence: str, columns: Iterable[str] | None = None) -> pa.Table | None:
    """All complete files of one partition as one table (None when there are none)."""
    files = partition_files(root, sequence)
    if not files:
        return None
    return pa.concat_tables(
        pq.read_table(f, columns=list(columns) if columns else None) for f in files
    )


def done_frames(root: Path, sequence: str, config_hash: str, engine: str) -> set[int]:
    """Frames of a sequence already in the table for this config hash and engine."""
    table = read_rows(root, sequence, ["frame", "config_hash", "engine"])
    if table is None:
        return set()
    mask = np.logical_and(
        np.asarray(table["config_hash"].to_pylist()) == config_hash,
        np.asarray(table["engine"].to_pylist()) == engine,
    )
    return set(np.asarray(table["frame"].to_pylist())[mask].tolist())


def cleanup_temporary(root: Path, min_age_s: float = 3600.0) -> int:
    """Remove temporary files a killed job left behind; returns how many.

    Only files older than `min_age_s` go, so a job running beside this one keeps its own.
    """
    import time

    n = 0
    for tmp in Path(root).glob("sequence=*/.*.tmp"):
        if time.time() - tmp.stat().st_mtime >= min_age_s:
            tmp.unlink(missing_ok=True)
            n += 1
    return n
