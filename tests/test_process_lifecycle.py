"""One temporary Prefect server per command, shared by its worker processes, and nothing left
behind when the command is killed with SIGKILL (the server and the process-pool workers die with
it). A real `neucov generate` in a subprocess, watched through /proc."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import pytest
from service_utils import descendants, start_group, stop_tree, tail

REPO = Path(__file__).resolve().parents[1]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "NEUCOV_"))}
    env.update(
        PREFECT_HOME=str(tmp_path / "prefect_home"),
        PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="240",
        OMP_NUM_THREADS="1",
        PYTHONPATH=str(REPO),
    )
    return env


def _generate_args(catalog, *sets: str) -> list[str]:
    args = [sys.executable, "-m", "neucov.flows.cli", "--catalog", str(catalog.file)]
    args += ["--data-root", str(catalog.file.parent / "data"), "generate"]
    args += ["--dataset", "sim", "--sequence", "00", "--profile", "test"]
    for item in sets:
        args += ["--set", item]
    return args


def _wait(what: str, fn, timeout_s: float, proc, log: Path):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(
                f"the command exited ({proc.returncode}) before {what}:\n" + tail(log)
            )
        value = fn()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"{what}: not within {timeout_s:.0f} s\n{tail(log)}")


@pytest.mark.services
@pytest.mark.slow
def test_sigkill_of_generate_leaves_no_process_behind(sim_root, catalog_for, tmp_path):
    catalog = catalog_for(sim_root)
    log = tmp_path / "generate.log"
    # Long enough to be killed mid-shard: 2 process workers, many trials per frame.
    args = _generate_args(
        catalog,
        "generation.task_runner=processes",
        "generation.max_workers=2",
        "generation.shard_size=2",
        "perturbation.n_trials=3000",
    )
    proc = start_group(args, _env(tmp_path), REPO, log)
    try:

        def tree() -> dict[int, str]:
            return {p: _cmdline(p) for p in descendants(proc.pid)}

        def server_and_two_workers():
            t = tree()
            servers = [p for p, c in t.items() if "uvicorn" in c]
            workers = [p for p, c in t.items() if "multiprocessing" in c and "spawn" in c]
            return t if servers and len(workers) >= 2 else None

        found = _wait("a server and two workers", server_and_two_workers, 400, proc, log)
        servers = [p for p, c in found.items() if "uvicorn" in c]
        assert len(servers) == 1, f"one temporary server per command, got {found}"
        # The workers must not have started servers of their own.
        time.sleep(3)
        later = tree()
        assert len([p for p, c in later.items() if "uvicorn" in c]) == 1, later
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        watched = set(later)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_alive(p) for p in watched):
            time.sleep(0.2)
        left = {p: _cmdline(p) for p in watched if _alive(p)}
        assert not left, f"processes survived a SIGKILL of `neucov generate`: {left}"
    finally:
        stop_tree(proc, grace_s=5)


@pytest.mark.services
@pytest.mark.slow
def test_one_frame_generate_starts_one_server_and_logs_without_errors(
    sim_root, catalog_for, tmp_path
):
    """The whole command in a subprocess on the temporary server: it completes, the library's
    log lines are on the console, no ERROR, no traceback, no telemetry."""
    catalog = catalog_for(sim_root)
    log = tmp_path / "generate.log"
    args = _generate_args(
        catalog,
        "generation.task_runner=processes",
        "generation.max_workers=1",
        "split.n_train=1",
        "split.n_val=0",
        "split.n_test=0",
        "perturbation.n_trials=2",
    )
    proc = start_group(args, _env(tmp_path), REPO, log)
    seen_servers: set[int] = set()
    try:
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 400:
            seen_servers |= {p for p in descendants(proc.pid) if "uvicorn" in _cmdline(p)}
            time.sleep(0.2)
        assert proc.poll() == 0, tail(log)
    finally:
        stop_tree(proc, grace_s=5)
    text = log.read_text()
    assert len(seen_servers) == 1, (seen_servers, text[-3000:])
    assert "temporary Prefect server" in text  # a neucov.* log line on the console
    assert "| 1 |" in text or "| 1 | 0 |" in text, text[-3000:]
    for noise in ("ERROR", "Traceback", "telemetry", "database is locked"):
        assert noise not in text, f"{noise!r} in the output:\n{text[-4000:]}"


def test_log_level_option_puts_library_lines_on_the_console(tmp_path, capsys):
    """`--log-level` decides which neucov.* lines reach the console; a bad level is refused."""
    import logging

    from typer.testing import CliRunner

    from neucov.flows.cli import app

    runner = CliRunner()
    catalog = ["--catalog", str(REPO / "data_catalog.yaml"), "--data-root", str(tmp_path)]
    logger = logging.getLogger("neucov.sim.test")
    try:
        result = runner.invoke(app, [*catalog, "info"])
        assert result.exit_code == 0, result.output
        capsys.readouterr()
        logger.info("scan %d ready", 7)
        logger.debug("hidden detail")
        err = capsys.readouterr().err
        assert "INFO    neucov.sim.test: scan 7 ready" in err and "hidden" not in err
        runner.invoke(app, [*catalog, "--log-level", "warning", "info"])
        logger.info("not shown")
        logger.warning("shown")
        err = capsys.readouterr().err
        assert "not shown" not in err and "WARNING neucov.sim.test: shown" in err
        bad = runner.invoke(app, [*catalog, "--log-level", "LOUD", "info"])
        assert bad.exit_code == 2 and "--log-level" in bad.output
    finally:
        logging.getLogger("neucov").setLevel(logging.NOTSET)
