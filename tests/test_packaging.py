"""The package works once installed: a wheel built from the checkout, installed into a fresh
virtual environment in another folder, runs `neucov simulate`, `generate` and `sql` on the test
profile with the catalog and the flows it ships; it has no top-level `flows` package.

The fresh environment gets its third-party packages one of two ways: by default from this
environment's site-packages (a .pth line: quick, the same versions the suite tests), or, with
NEUCOV_WHEEL_TEST_FULL=1, by pip from the wheel's own requirements (what a user's install does;
a few minutes more).
"""

from __future__ import annotations

import os
import site
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_every_package_of_the_checkout_is_in_the_wheel_list():
    """pyproject lists packages by hand (flows/ is mapped to neucov.flows): a new subpackage
    must be added there, or the wheel would silently lack it."""
    listed = set(
        tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        ".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "neucov").rglob("__init__.py")
    } | {"neucov.flows"}
    assert listed == found


def _run(args, cwd: Path, env: dict[str, str], timeout: float = 900) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )
    assert proc.returncode == 0, (
        f"{args} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    )
    return proc


@pytest.mark.slow
def test_a_wheel_installed_elsewhere_simulates_generates_and_queries(tmp_path):
    # Built from the tracked files alone, as a clean clone would: a stale build/ in the checkout
    # (setuptools reuses it) once hid a package-data path that no longer existed.
    source = tmp_path / "source"
    tracked = _run(["git", "ls-files", "-z"], REPO, dict(os.environ)).stdout.split("\0")
    for name in filter(None, tracked):
        src, dst = REPO / name, source / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            dst.symlink_to(os.readlink(src))
        elif src.is_file():
            dst.write_bytes(src.read_bytes())
            dst.chmod(src.stat().st_mode)
    wheels = tmp_path / "wheels"
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            str(source),
            "-w",
            str(wheels),
        ],
        source,
        dict(os.environ),
    )
    (wheel,) = wheels.glob("neucov-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "neucov/flows/data_catalog.yaml" in names and "neucov/flows/generate.py" in names
    assert not [n for n in names if n.startswith("build/")]
    assert not [n for n in names if n.startswith("flows/")], "a top-level `flows` package"

    venv = tmp_path / "elsewhere" / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path, dict(os.environ))
    py = venv / "bin" / "python"
    if os.environ.get("NEUCOV_WHEEL_TEST_FULL") == "1":
        _run(
            [str(py), "-m", "pip", "install", "-q", "torch==2.13.0", str(wheel)],
            tmp_path,
            dict(os.environ),
            timeout=1800,
        )
    else:
        # This environment's third-party packages, after the new one's own site-packages; the
        # checkout's editable install is not among them (its .pth is not processed from there).
        new_site = next((venv / "lib").glob("python*/site-packages"))
        (new_site / "zz_deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
        _run(
            [str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
            tmp_path,
            dict(os.environ),
        )

    work = tmp_path / "elsewhere" / "work"  # no catalog here: the shipped one must be found
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "NEUCOV_"))}
    env.pop("PYTHONPATH", None)
    env.update(
        PREFECT_HOME=str(tmp_path / "prefect_home"),
        PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="300",
        MLFLOW_TRACKING_URI=f"sqlite:///{tmp_path / 'mlflow.db'}",
    )
    where = _run([str(py), "-c", "import neucov, neucov.flows; print(neucov.__file__)"], work, env)
    assert str(venv) in where.stdout, where.stdout
    no_flows = subprocess.run(
        [str(py), "-c", "import flows"], cwd=work, env=env, capture_output=True, check=False
    )
    assert no_flows.returncode != 0

    neucov = str(venv / "bin" / "neucov")
    _run([neucov, "simulate", "--profile", "test", "--set", "sim.n_scans=12"], work, env)
    assert (work / "data" / "sim" / "sequences" / "00" / "velodyne" / "000011.bin").is_file()
    gen = _run(
        [
            neucov,
            "generate",
            "--profile",
            "test",
            "-s",
            "00",
            "--set",
            "split.n_train=2",
            "--set",
            "split.n_val=0",
            "--set",
            "split.n_test=0",
            "--set",
            "perturbation.n_trials=3",
        ],
        work,
        env,
    )
    assert "| 2 | 0 |" in gen.stdout, gen.stdout
    out = _run([neucov, "sql", "SELECT count(*) AS n FROM covariances", "-f", "json"], work, env)
    assert out.stdout.strip() == '[{"n": 2}]'
