"""A tracking server that is down or silent gives a clear error within 30 s: the CLI's check
before any work, and MLflow's own client under the defaults the CLI sets (a server that dies
mid-run)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from service_utils import free_port

REPO = Path(__file__).resolve().parents[1]
LIMIT_S = 30


@pytest.fixture
def silent_server():
    """A TCP server that accepts connections and never answers."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(16)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        sock.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(sock.accept()[0])
            except TimeoutError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{sock.getsockname()[1]}"
    stop.set()
    thread.join(2)
    for conn in held:
        conn.close()
    sock.close()


def _train(tmp_path: Path, uri: str) -> tuple[subprocess.CompletedProcess, float]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "MLFLOW_"))}
    env["MLFLOW_TRACKING_URI"] = uri
    args = [sys.executable, "-m", "neucov.flows.cli", "--catalog", str(REPO / "data_catalog.yaml")]
    args += ["--data-root", str(tmp_path), "train", "--profile", "test"]
    t0 = time.monotonic()
    proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=120, check=False)
    return proc, time.monotonic() - t0


def test_a_dead_tracking_server_is_a_clear_error_in_seconds(tmp_path):
    uri = f"http://127.0.0.1:{free_port()}"
    proc, seconds = _train(tmp_path, uri)
    assert proc.returncode == 2, proc.stderr
    assert f"MLflow tracking server {uri} is not reachable" in proc.stderr
    assert "Traceback" not in proc.stderr and seconds < LIMIT_S


def test_a_silent_tracking_server_is_a_clear_error_within_30_s(tmp_path, silent_server):
    proc, seconds = _train(tmp_path, silent_server)
    assert proc.returncode == 2, proc.stderr
    assert "no answer within 5 s" in proc.stderr and silent_server in proc.stderr
    assert "Traceback" not in proc.stderr and seconds < LIMIT_S


def test_mlflow_itself_gives_up_within_30_s_under_the_cli_defaults(silent_server):
    """A server that goes silent after the check: MLflow's client, with the timeouts that
    `quiet_defaults` sets, raises instead of retrying for minutes."""
    code = (
        "import time, mlflow\n"
        "from neucov.flows.runtime import quiet_defaults\n"
        "quiet_defaults()\n"
        f"mlflow.set_tracking_uri({silent_server!r})\n"
        "t0 = time.monotonic()\n"
        "try:\n"
        "    mlflow.search_experiments()\n"
        "except Exception as exc:\n"
        "    print('raised', type(exc).__name__, round(time.monotonic() - t0, 1))\n"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    seconds = time.monotonic() - t0
    assert "raised" in proc.stdout, proc.stdout + proc.stderr
    assert seconds < LIMIT_S + 10, proc.stdout  # + the interpreter's and MLflow's start-up
    assert float(proc.stdout.split()[-1]) < LIMIT_S
