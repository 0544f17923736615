"""Helpers for tests that start real services: free ports, waiting for HTTP, process trees.

Every service is started in its own session (process group) so that stopping it reaches the
children it spawned (uvicorn, flow-run subprocesses); `stop_tree` also collects descendants that
moved to another group and checks that nothing is left behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on at the moment (the kernel's choice for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def start_group(
    args: Sequence[str], env: Mapping[str, str], cwd: Path, log_path: Path
) -> subprocess.Popen:
    """Start `args` in a new session with stdout and stderr going to `log_path`."""
    with open(log_path, "wb") as log:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(
            list(args),
            env=dict(env),
            cwd=cwd,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )


def tail(path: Path, n_chars: int = 4000) -> str:
    """The end of a log file, for assertion messages."""
    try:
        return path.read_text(errors="replace")[-n_chars:]
    except FileNotFoundError:
        return f"(no log at {path})"


def wait_json(
    url: str,
    timeout_s: float,
    proc: subprocess.Popen | None = None,
    log_path: Path | None = None,
    interval_s: float = 0.5,
):
    """GET `url` until it answers 200 with JSON; return the decoded body.

    Fails early, with the end of the log, when `proc` exits before the service answers.
    """
    deadline = time.monotonic() + timeout_s
    last_error = "no attempt"
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(
                f"{proc.args[:4]} exited with {proc.returncode} before {url} answered:\n"
                + (tail(log_path) if log_path else "")
            )
        try:
            with urllib.request.urlopen(url, timeout=5) as resp:
                if resp.status == 200:
                    return json.loads(resp.read())
                last_error = f"HTTP {resp.status}"
        except (urllib.error.URLError, ConnectionError, TimeoutError, ValueError) as exc:
            last_error = f"{type(exc).__name__}: {exc}"
        time.sleep(interval_s)
    raise AssertionError(
        f"{url} did not answer within {timeout_s:.0f} s ({last_error}):\n"
        + (tail(log_path) if log_path else "")
    )


def _children_map() -> dict[int, list[int]]:
    """Parent pid -> child pids, read from /proc (Linux)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        # The command name is in parentheses and may contain spaces: split after the last ")".
        fields = stat.rsplit(")", 1)[1].split()
        children.setdefault(int(fields[1]), []).append(int(entry))
    return children


def descendants(pid: int) -> set[int]:
    """Every living process below `pid` (children, grandchildren, ...)."""
    children = _children_map()
    found: set[int] = set()
    stack = [pid]
    while stack:
        for child in children.get(stack.pop(), []):
            if child not in found:
                found.add(child)
                stack.append(child)
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited; only its parent's wait is missing


def _signal_all(groups: set[int], pids: set[int], sig: signal.Signals) -> None:
    """Signal each group once, then each pid outside those groups: a second SIGTERM would cut
    short the graceful shutdown the first one started (Prefect's runner pauses its schedules)."""
    for pgid in groups:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pgid, sig)
    for pid in pids:
        try:
            if os.getpgid(pid) in groups:
                continue
            os.kill(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


def _wait_gone(proc: subprocess.Popen, pids: set[int], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None and not any(_alive(p) for p in pids - {proc.pid}):
            return True
        time.sleep(0.2)
    return False


def stop_tree(proc: subprocess.Popen, grace_s: float = 20.0) -> set[int]:
    """Stop a process started by `start_group` and everything below it: SIGTERM its process
    group and every descendant, SIGKILL what is left after `grace_s`, reap `proc`. Returns the
    pids still alive at the end (empty when the whole tree is gone); safe to call twice.

    The tree is collected before signalling: a child whose parent exits is re-parented to init
    and could no longer be found from `proc`.
    """
    groups = {proc.pid}  # start_group made `proc` a session and group leader
    if proc.poll() is not None:
        # Reaped: its pid may belong to someone else now, but not its group id, which Linux does
        # not reuse while a member of the group lives.
        _signal_all(groups, set(), signal.SIGKILL)
        return set()
    tree = {proc.pid} | descendants(proc.pid)
    for pid in tree:
        with contextlib.suppress(ProcessLookupError):
            groups.add(os.getpgid(pid))
    groups.discard(os.getpgrp())  # never signal the test runner's own group
    _signal_all(groups, tree, signal.SIGTERM)
    if not _wait_gone(proc, tree, grace_s):
        tree |= descendants(proc.pid)
        _signal_all(groups, tree, signal.SIGKILL)
        _wait_gone(proc, tree, 5.0)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=5)
    return {p for p in tree if _alive(p)}
