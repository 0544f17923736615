"""Compile fast_icp.cpp once into a cached shared library and load it through ctypes.

The library has a plain C ABI (no Python or torch headers), so a first build takes a few seconds
with the system's C++ compiler and OpenMP. The cache lives in $NEUCOV_NATIVE_CACHE, else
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


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL:
    """The compiled kernel, building it first if the cache has none.

    Raises
    ------
    NativeBuildError : when no C++ compiler is found or compilation fails.
    """
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        raise NativeBuildError("no C++ compiler (g++ or $CXX) on PATH")
    lib_path = _library_path(compiler)
    if not lib_path.is_file():
        lib_path.parent.mkdir(parents=True, exist_ok=True)
        # Build under a temporary name and rename, so concurrent processes never load half a file.
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib_path.parent)
        os.close(fd)
        cmd = [compiler, *FLAGS, str(SOURCE), "-o", tmp]
        log.info("compiling the fast ICP kernel: %s", " ".join(cmd))
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            Path(tmp).unlink(missing_ok=True)
            raise NativeBuildError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
        os.replace(tmp, lib_path)
    try:
        lib = ctypes.CDLL(str(lib_path))
    except OSError as exc:
        raise NativeBuildError(f"cannot load {lib_path}: {exc}") from exc
    _declare(lib)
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
        p,
        p,
        p,
        p,
        p,
    ]
