"""The fast ICP kernel is built when the package is built: a wheel carries it, and from an
installed copy of that wheel, with no compiler on PATH and an empty first-use cache, the engine
runs the native kernel (and matches Open3D on a small problem)."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow

SNIPPET = r"""
import numpy as np
from neucov.icp._native import build
from neucov.icp.engine import IcpConfig, IcpProblem
from neucov.icp.fast_engine import FastEngine
from neucov.icp.open3d_engine import Open3dEngine
from neucov.lie import se3_exp
assert build.__file__.startswith(INSTALLED), build.__file__
rng = np.random.default_rng(0)
g = np.stack(np.meshgrid(np.linspace(-5, 5, 21), np.linspace(-5, 5, 21)), -1).reshape(-1, 2)
floor = np.c_[g, np.zeros(len(g))]
wall_x = np.c_[np.full(len(g), 6.0), g]
wall_y = np.c_[g[:, 0], np.full(len(g), 6.0), g[:, 1]]
pts = np.concatenate([floor, wall_x, wall_y])
nrm = np.concatenate([np.tile([0, 0, 1.0], (len(g), 1)), np.tile([1.0, 0, 0], (len(g), 1)),
                      np.tile([0, 1.0, 0], (len(g), 1))])
problem = IcpProblem(pts + rng.normal(0, 0.01, pts.shape), pts, nrm)
T0 = se3_exp(rng.normal(size=(6, 6)) * 0.05)
params = IcpConfig(max_correspondence_m=1.0, max_iterations=30)
fast = FastEngine(params, device="native")
a = fast.register(problem, T0).T_map_scan
b = Open3dEngine(params, count_iterations=False).register(problem, T0).T_map_scan
print(fast.backend, build.load.source, float(np.abs(a - b).max()))
"""


def test_an_installed_wheel_runs_the_kernel_built_with_it_without_a_compiler(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
         "-w", str(wheels), str(REPO)],
        check=True, capture_output=True, timeout=900,
    )  # fmt: skip
    (wheel,) = wheels.glob("neucov-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("neucov/icp/_native/_fast_icp") and n.endswith(".so") for n in names)
    assert "neucov/icp/_native/_fast_icp.sha256" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    bare_bin = tmp_path / "bin"  # PATH holds nothing: no g++, no c++
    bare_bin.mkdir()
    env = {
        k: v for k, v in os.environ.items() if k not in ("CXX", "CC", "PYTHONPATH", "VIRTUAL_ENV")
    }
    env.update(
        PATH=str(bare_bin),
        PYTHONPATH=str(site),
        NEUCOV_NATIVE_CACHE=str(tmp_path / "empty-cache"),
    )
    proc = subprocess.run(
        [sys.executable, "-c", f"INSTALLED = {str(site)!r}\n" + SNIPPET],
        env=env, capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    backend, source, diff = proc.stdout.split()[-3:]
    assert (backend, source) == ("native", "installed")
    assert float(diff) < 1e-9
    assert not (tmp_path / "empty-cache").exists()  # nothing was compiled
