"""`neucov doctor`: one line per thing a run needs, each checked for real.

Every check returns a `Check` (ok, warn or fail, and what was found); none raises. The Prefect
and MLflow checks speak HTTP with the standard library only (the library does not import them).
"""

from __future__ import annotations

import ctypes.util
import os
import shutil
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Check:
    name: str
    status: str  # "ok", "warn" or "fail"
    detail: str


def _http_ok(url: str, timeout_s: float = 5.0) -> str | None:
    """None when `url` answers 200, else what went wrong."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp:
            return None if resp.status == 200 else f"HTTP {resp.status}"
    except urllib.error.HTTPError as exc:
        return f"HTTP {exc.code}"
    except (OSError, ValueError) as exc:
        return f"{type(exc).__name__}: {getattr(exc, 'reason', exc)}"


def check_libusb() -> Check:
    found = ctypes.util.find_library("usb-1.0")
    if found:
        return Check("libusb", "ok", f"{found} (Open3D needs it)")
    return Check("libusb", "fail", "libusb-1.0 missing; Open3D will not import: "
                 "sudo apt-get install libusb-1.0-0")  # fmt: skip


def check_open3d() -> Check:
    try:
        import open3d

        return Check("open3d", "ok", f"open3d {open3d.__version__}")
    except Exception as exc:  # an ImportError or OSError from its shared libraries
        return Check("open3d", "fail", f"cannot import: {type(exc).__name__}: {exc}")


def check_kernel() -> Check:
    """The fast ICP engine's C++/OpenMP kernel: compiled (or found compiled) and loaded."""
    compiler = shutil.which(os.environ.get("CXX", "g++"))
    if compiler is None:
        return Check("compiler", "warn", "no C++ compiler: the fast engine uses its slower torch "
                     "path (sudo apt-get install g++)")  # fmt: skip
    try:
        from neucov.icp._native.build import load

        t0 = time.perf_counter()
        load()
        return Check("kernel", "ok", f"fast ICP kernel loaded with {compiler} "
                     f"({time.perf_counter() - t0:.1f} s)")  # fmt: skip
    except Exception as exc:  # a compiler error is reported, not raised
        return Check("kernel", "fail", f"the fast ICP kernel does not build with {compiler}: "
                     f"{type(exc).__name__}: {str(exc)[:300]}")  # fmt: skip


def check_prefect_api() -> Check:
    url = os.environ.get("PREFECT_API_URL")
    if not url:
        return Check("prefect", "ok", "PREFECT_API_URL not set: each command starts one "
                     "temporary server (schedules need `prefect server start`)")  # fmt: skip
    problem = _http_ok(url.rstrip("/") + "/health")
    if problem is None:
        return Check("prefect", "ok", f"Prefect API {url} answers")
    return Check("prefect", "fail", f"Prefect API {url} does not answer ({problem})")


def check_tracking(uri: str) -> Check:
    if uri.startswith(("http://", "https://")):
        from neucov.errors import ConfigError
        from neucov.flows.runtime import check_tracking_server

        try:  # /health and one API call: a server whose backend store is down answers /health
            check_tracking_server(uri, timeout_s=5.0, attempts=1)
        except ConfigError as exc:
            problem = getattr(exc, "problem", exc)
            return Check("tracking", "fail", f"MLflow server {uri} does not answer ({problem})")
        return Check("tracking", "ok", f"MLflow server {uri} answers")
    if uri.startswith("sqlite:///"):
        folder = os.path.dirname(uri.removeprefix("sqlite:///")) or "."
        while folder and not os.path.isdir(folder):  # created on first use: the first existing
            folder = os.path.dirname(folder)
        if os.access(folder or ".", os.W_OK):
            return Check("tracking", "ok", f"{uri} (SQLite; {folder} is writable)")
        return Check("tracking", "fail", f"{uri}: {folder} is not writable")
    return Check("tracking", "warn", f"{uri}: not checked (neither http nor sqlite)")


def check_datasets(catalog) -> list[Check]:
    out = []
    for name in catalog.sequence_datasets():
        root = catalog.path(name)
        if not root.is_dir():
            out.append(Check(f"data {name}", "warn", f"{root} does not exist"))
            continue
        sequences = catalog.sequences(name)
        status = "ok" if sequences else "warn"
        detail = f"{root}: {len(sequences)} sequence(s) {', '.join(sequences[:8])}".rstrip()
        out.append(Check(f"data {name}", status, detail))
    return out


def run_checks(catalog) -> list[Check]:
    checks: list[Callable[[], Check]] = [check_libusb, check_open3d, check_kernel,
                                         check_prefect_api]  # fmt: skip
    results = [c() for c in checks]
    results.append(check_tracking(catalog.tracking_uri))
    results.extend(check_datasets(catalog))
    return results
