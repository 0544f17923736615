"""Shared fixtures. The real KITTI sample lives outside the repository, in ../shared/kitti."""

from __future__ import annotations

from pathlib import Path

import pytest

KITTI_ROOT = Path(__file__).resolve().parents[2] / "shared" / "kitti"


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """Root of the real KITTI odometry sample (sequences/00 with 41 scans, poses 00-10)."""
    if not (KITTI_ROOT / "sequences" / "00" / "calib.txt").is_file():
        pytest.skip(f"real KITTI sample not found at {KITTI_ROOT}")
    return KITTI_ROOT


REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def sim_root(tmp_path_factory) -> Path:
    """A short simulated sequence "00" (reduced sensor resolution), made once per test session.

    Tests must not modify it; copy it first (see `sim_copy`).
    """
    from neucov.sim import SimConfig, simulate_sequence

    root = tmp_path_factory.mktemp("sim")
    simulate_sequence(root, "00", SimConfig(n_scans=30, seed=0, n_beams=32, n_azimuth=512))
    return root


@pytest.fixture
def sim_copy(sim_root, tmp_path) -> Path:
    """A private copy of the simulated sequence that a test may corrupt."""
    import shutil

    dst = tmp_path / "sim"
    shutil.copytree(sim_root, dst)
    return dst


@pytest.fixture
def catalog_for(tmp_path, monkeypatch):
    """A catalog over the shipped data_catalog.yaml with ${data_root} in tmp and `sim` pointing at
    the given folder."""
    from neucov.flows.catalog import Catalog

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("PREFECT_API_URL", raising=False)

    def make(sim_path: Path, data_root: Path | None = None) -> Catalog:
        text = (
            (REPO / "data_catalog.yaml")
            .read_text()
            .replace("path: ${data_root}/sim", f"path: {sim_path}")
        )
        path = tmp_path / "data_catalog.yaml"
        path.write_text(text)
        return Catalog.load(path, data_root or tmp_path / "data")

    return make


@pytest.fixture(scope="session")
def prefect_harness(tmp_path_factory):
    """One temporary Prefect server for the session's flow tests (start-up takes 15-75 s here).

    Yields the API URL so subprocesses and Dask workers can use the same server.
    """
    import os

    os.environ.setdefault("PREFECT_HOME", str(tmp_path_factory.mktemp("prefect_home")))
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "300")
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=300):
        yield PREFECT_API_URL.value()


@pytest.fixture
def torch_one_thread():
    """One torch thread for the test: the test machine's two cores are shared by pytest workers
    and the native kernels, and one thread per test process is fastest there."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(autouse=True)
def _neucov_logger_restored():
    """A CLI call in a test gives the `neucov` logger its console handler and stops it
    propagating (flows.runtime.configure_logging); undo that so caplog sees later tests' lines."""
    import logging

    yield
    logger = logging.getLogger("neucov")
    for handler in [h for h in logger.handlers if type(h).__name__ == "_NeucovConsole"]:
        logger.removeHandler(handler)
    logger.propagate = True
    logger.setLevel(logging.NOTSET)


@pytest.fixture
def data_root(tmp_path) -> Path:
    """A data root whose covariances table holds three rows of sequence 00 (the SQL tests')."""
    import numpy as np
    from test_tables_sql import _cov_row

    from neucov import tables

    root = tmp_path / "data"
    covs = [np.diag(np.arange(1.0, 7.0)) * (f + 1) for f in range(3)]
    tables.write(
        root / "tables" / "covariances",
        "covariances",
        tables.to_table("covariances", [_cov_row(f, c) for f, c in enumerate(covs)], "00"),
    )
    return root
