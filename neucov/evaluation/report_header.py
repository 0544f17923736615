"""The report's header: what produced its numbers, and which Kalman evaluation it reports.

Profile and config hashes, the code's git commit (the package version outside a checkout), the
date, the machine (processor, cores, memory), the table versions read, the covariances'
configuration from the configs table; and the choice of the kf_results evaluation when none is
named (the newest made on the report's covariances).
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from neucov import tables as tbl

#: The tables a report reads.
TABLES = ("covariances", "predictions", "kf_results", "configs", "trials")


def code_version() -> dict[str, Any]:
    """{"commit", "source", "dirty"}: the git commit of the checkout the package is imported
    from (dirty: tracked files changed), else the package version (source "package")."""
    import neucov

    here = Path(neucov.__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=here, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()

    try:
        # The package must be this checkout's own neucov/, not an install inside another repo.
        if (Path(git("rev-parse", "--show-toplevel")) / "neucov").resolve() == here:
            commit = git("rev-parse", "HEAD")
            dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
            return {"commit": commit, "source": "git", "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        pass
    return {"commit": f"neucov {neucov.__version__}", "source": "package", "dirty": False}


def commit_label(code: Mapping[str, Any] | None = None, short: bool = False) -> str:
    """The commit of `code_version` (default: this checkout's) as results record it, marked
    " (with uncommitted changes)" when tracked files differ from it; ``short``: 7 characters."""
    code = code_version() if code is None else code
    commit = code["commit"][:7] if short and code["source"] == "git" else code["commit"]
    return commit + (" (with uncommitted changes)" if code.get("dirty") else "")


def result_header(script: str, what: str, config_hash: str) -> dict[str, Any]:
    """The fields a measurement script's result file opens with: what it measured, the script,
    the covariances' config hash, the commit of the code (taken now: call it before measuring,
    so a file edited during a long run cannot mark it), the date (UTC) and the machine."""
    import datetime as dt

    return {
        "what": what,
        "script": script,
        "config_hash": config_hash,
        "commit": commit_label(),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": {"node": platform.node(), "python": platform.python_version()},
    }


def write_result(path: str | Path, header: Mapping[str, Any], seconds: float, **body: Any) -> Path:
    """Write a measurement script's result file: `result_header`'s fields, the run's seconds,
    then ``body``, as indented JSON."""
    path = Path(path)
    record = {**header, "seconds": round(seconds, 1), **body}
    path.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {path}")
    return path


def machine() -> dict[str, Any]:
    """Processor name, logical cores, memory (GiB) and platform of this machine."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        memory = math.nan
    return {
        "processor": name,
        "cores": os.cpu_count(),
        "memory_gib": round(memory, 1),
        "platform": platform.platform(),
    }


def table_versions(roots: Mapping[str, str]) -> dict[str, int | None]:
    """Each table's current Delta version (None: no table yet)."""
    return {name: tbl.version(roots[name]) for name in TABLES if name in roots}


def config_summary(con, config_hash: str) -> dict[str, Any]:
    row = con.execute(
        "SELECT profile, config FROM configs WHERE config_hash = ?", [config_hash]
    ).fetchone()
    if row is None:
        return {}
    cfg = json.loads(row[1])
    p, lm = cfg.get("perturbation", {}), cfg.get("local_map", {})
    return {
        "profile": row[0],
        "regime": p.get("regime"),
        "n_trials": p.get("n_trials"),
        "sigma_m": p.get("sigma_m"),
        "sigma_deg": p.get("sigma_deg"),
        "map_draws": lm.get("map_draws"),
        "split_mode": cfg.get("split", {}).get("mode"),
    }


# -- choosing the Kalman evaluation -----------------------------------------------------------


def choose_kf_hash(
    rows: Sequence[Mapping[str, Any]], history: Sequence[Mapping[str, Any]], config_hash: str
) -> tuple[str | None, str]:
    """(evaluation hash, why): the newest kf_results evaluation whose commits say it ran on
    ``config_hash``'s covariances, else the newest evaluation; (None, why) without rows."""
    if not rows:
        return None, "the kf_results table has no rows"
    newest: dict[str, Any] = {}
    for r in rows:
        h = r["config_hash"]
        newest[h] = max(newest.get(h, r["created_at"]), r["created_at"])
    on_ours = set()
    for commit in history:
        try:
            params = json.loads(commit.get("params") or "{}")
        except (TypeError, ValueError):
            continue
        if isinstance(params, dict) and params.get("covariance_config_hash") == config_hash:
            on_ours.add(commit.get("config_hash"))
    candidates = [h for h in newest if h in on_ours]
    if candidates:
        return max(candidates, key=newest.__getitem__), f"newest on covariances {config_hash}"
    return max(newest, key=newest.__getitem__), (
        f"newest evaluation (none records covariances {config_hash})"
    )


def header_markdown(h: Mapping[str, Any]) -> str:
    code, m = h["code"], h["machine"]
    commit = commit_label(code)
    versions = ", ".join(
        f"{n} v{t['version']}" if t["version"] is not None else f"{n} (none)"
        for n, t in h["tables"].items()
    )
    lines = [
        f"- profile `{h['profile']}`; covariances config hash `{h['covariance_config_hash']}` "
        f"(engine {h['engine']})",
        f"- Kalman evaluation config hash `{h['kalman_config_hash']}` "
        f"({h['kalman_config_chosen']})",
        f"- code: {'commit' if code['source'] == 'git' else 'package'} `{commit}`",
        f"- date (UTC): {h['date_utc']}",
        f"- machine: {m['processor']}, {m['cores']} cores, {m['memory_gib']} GiB memory",
        f"- tables read: {versions}",
    ]
    c = h.get("config") or {}
    if c:
        lines.append(
            f"- covariances: regime `{c.get('regime')}`, {c.get('n_trials')} trials per scan from "
            f"sigma {c.get('sigma_m')} m / {c.get('sigma_deg')} deg, {c.get('map_draws')} map "
            f"draw(s), split mode `{c.get('split_mode')}`"
        )
    for model in h.get("models", []):
        lines.append(f"- model `{model['model_name']}`: {model['model_uri']}")
    for run in h.get("mlflow_runs", []):
        lines.append(
            "- MLflow run " + ", ".join(f"{k} {v}" for k, v in run.items() if v is not None)
        )
    return "\n".join(lines)
