"""Load the fast ICP kernel through ctypes: the build made at install time, else one compiled
at first use.

The library has a plain C ABI (no Python or torch headers). `pip install` builds it beside this
file (setup.py; `_fast_icp*.so` with the hash of its source in `_fast_icp.sha256`), and that
build is used when its source hash matches the source here. Otherwise fast_icp.cpp is compiled
once with the system's C++ compiler and OpenMP into a cache: $NEUCOV_NATIVE_CACHE, else
$XDG_CACHE_HOME/neucov/native, else ~/.cache/neucov/native, under a name that hashes the source,
the compiler flags and the machine, so an edited kernel or another CPU gets its own build.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("fast_icp.cpp")
# No FMA contraction and no fast-math: the sums must round like Open3D's generic x86-64 build.
FLAGS = ["-O3", "-std=c++17", "-fPIC", "-shared", "-fopenmp", "-ffp-contract=off"]


class NativeBuildError(RuntimeError):
    """The kernel could not be compiled or loaded (no compiler, no OpenMP, ...)."""


def cache_dir() -> Path:
    """Folder that holds the compiled libraries."""
    if env := os.environ.get("NEUCOV_NATIVE_CACHE"):
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "neucov" / "native"


def _library_path(compiler: str) -> Path:
    key = hashlib.sha256()
    key.update(SOURCE.read_bytes())
    key.update(" ".join([compiler, *FLAGS, platform.machine(), platform.system()]).encode())
    return cache_dir() / f"fast_icp_{key.hexdigest()[:16]}.so"


def installed_library() -> Path | None:
    """The kernel built at install time, if it was built from this very source."""
    stamp = SOURCE.with_name("_fast_icp.sha256")
    built = sorted(SOURCE.parent.glob("_fast_icp*.so"))
    if not built or not stamp.is_file():
        return None
    if stamp.read_text().strip() != hashlib.sha256(SOURCE.read_bytes()).hexdigest():
        log.info("the installed fast ICP kernel is older than its source; not used")
        return None
    return built[0]


def compile_kernel(compiler: str, source: Path, out: Path, extra_flags: Sequence[str] = ()) -> None:
    """Compile a kernel source with the package's flags (and `extra_flags`, e.g. -D) into `out`.

    Raises NativeBuildError with the compiler's message when it fails."""
    cmd = [compiler, *FLAGS, *extra_flags, str(source), "-o", str(out)]
    log.info("compiling the fast ICP kernel: %s", " ".join(cmd))
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise NativeBuildError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL:
    """The kernel: the install-time build when current, else the cached first-use build,
    compiling it first if the cache has none.

    Raises
    ------
    NativeBuildError : when neither exists and no C++ compiler is found or compilation fails.
    """
    installed = installed_library()
    if installed is not None:
        try:
            lib = ctypes.CDLL(str(installed))
            _declare(lib)
            load.source = "installed"
            return lib
        except OSError as exc:
            log.warning("cannot load the installed kernel %s (%s); building one", installed, exc)
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        raise NativeBuildError(
            "no kernel built at install time and no C++ compiler (g++ or $CXX) on PATH"
        )
    lib_path = _library_path(compiler)
    if not lib_path.is_file():
        lib_path.parent.mkdir(parents=True, exist_ok=True)
        # Build under a temporary name and rename, so concurrent processes never load half a file.
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib_path.parent)
        os.close(fd)
        try:
            compile_kernel(compiler, SOURCE, Path(tmp))
        except NativeBuildError:
            Path(tmp).unlink(missing_ok=True)
            raise
        os.replace(tmp, lib_path)
    try:
        lib = ctypes.CDLL(str(lib_path))
    except OSError as exc:
        raise NativeBuildError(f"cannot load {lib_path}: {exc}") from exc
    _declare(lib)
    load.source = "first-use build"
    return lib


class NcgGrid(ctypes.Structure):
    """Mirror of the kernel's NcgGrid struct (pointers into arrays the caller keeps alive)."""

    _fields_ = [
        ("origin", ctypes.c_double * 3),
        ("cell", ctypes.c_double),
        ("dims", ctypes.c_int32 * 3),
        ("start", ctypes.c_void_p),
        ("entries", ctypes.c_void_p),
        ("rho", ctypes.c_void_p),
        ("records", ctypes.c_void_p),
        ("lo", ctypes.c_double * 3),
        ("hi", ctypes.c_double * 3),
    ]


def _declare(lib: ctypes.CDLL) -> None:
    p, i64, i32, dbl = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int, ctypes.c_double
    lib.ncg_grid_build.restype = p
    lib.ncg_grid_build.argtypes = [p, i64, dbl, dbl, dbl, p, p, p]
    lib.ncg_grid_export.restype = None
    lib.ncg_grid_export.argtypes = [p, p, p, p, p]
    lib.ncg_grid_free.restype = None
    lib.ncg_grid_free.argtypes = [p]
    lib.ncg_icp.restype = None
    lib.ncg_icp.argtypes = [
        ctypes.POINTER(NcgGrid),
        p,
        i64,
        p,
        i64,
        dbl,
        i32,
        dbl,
        dbl,
        i32,
        i32,
        i32,
        p,
        p,
        p,
        p,
        p,
    ]
