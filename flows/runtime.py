"""How a neucov command lives among its processes: logging, one temporary Prefect server, and
children that die with their parent.

- `configure_logging(level)`: the library's `neucov.*` loggers print to the console at `level`
  and, through PREFECT_LOGGING_EXTRA_LOGGERS, reach the Prefect UI from inside runs.
- `quiet_defaults()`: the environment every process of a command inherits: Prefect's server
  analytics (telemetry) off, no warning for library logs outside a run, the log level.
- `temporary_server()`: when PREFECT_API_URL is not set, one Prefect API server for the whole
  command, started here as a child that the kernel kills with us (PR_SET_PDEATHSIG), and
  PREFECT_API_URL pointed at it so that every flow, process-pool worker and Dask worker of the
  command uses it instead of starting its own.
- `watch_parent(pid)`: run in each worker process (the process pool's initializer, and at import
  of `flows` where NEUCOV_PARENT_PID says so): when its parent dies, it dies too, whatever it
  was doing. A `kill -9` of `neucov generate` leaves nothing behind.

Prefect is imported only inside functions: `quiet_defaults` must run before Prefect reads its
settings.
"""

import contextlib
import ctypes
import functools
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
_PR_SET_PDEATHSIG = 1
PARENT_ENV = "NEUCOV_PARENT_PID"  # the pid whose death ends the process (set for children)
LEVEL_ENV = "NEUCOV_LOG_LEVEL"


def quiet_defaults(log_level: str = "INFO") -> None:
    """Set, where the user has not, the environment that keeps a command quiet and visible."""
    os.environ[LEVEL_ENV] = log_level.upper()
    extra = [x for x in os.environ.get("PREFECT_LOGGING_EXTRA_LOGGERS", "").split(",") if x]
    if "neucov" not in extra:
        os.environ["PREFECT_LOGGING_EXTRA_LOGGERS"] = ",".join([*extra, "neucov"])
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW", "ignore")
    # MLflow: no progress bars for artifact uploads in logs; a dead or silent tracking server
    # fails within seconds instead of 7 retries of up to 120 s each (measured: 4 min 20 s).
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")  # it would call out of the machine
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "1")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")


class _NeucovConsole(logging.StreamHandler):
    """The console handler of the `neucov` logger (a class of its own so it is added once).

    It writes to whatever sys.stderr is at the time, so lines land above a rich progress bar
    (which redirects stderr) and in a test runner's capture."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def configure_logging(level: str | int | None = None) -> logging.Logger:
    """`neucov.*` records at `level` (default $NEUCOV_LOG_LEVEL or INFO) on stderr.

    The `neucov` logger does not propagate to the root logger (whose Prefect console handler
    would print each line twice); Prefect adds its API handler to it from
    PREFECT_LOGGING_EXTRA_LOGGERS, so inside a run the same records reach the UI.
    """
    level = level or os.environ.get(LEVEL_ENV, "INFO")
    logger = logging.getLogger("neucov")
    logger.setLevel(level.upper() if isinstance(level, str) else level)
    if not any(isinstance(h, _NeucovConsole) for h in logger.handlers):
        handler = _NeucovConsole()
        handler.setFormatter(logging.Formatter(LOG_FORMAT, "%H:%M:%S"))
        logger.addHandler(handler)
    logger.propagate = False
    return logger


# -- children that die with their parent --------------------------------------------------------


def _set_pdeathsig(parent_pid: int) -> None:
    """In a freshly forked child: SIGKILL me when the thread that forked me dies."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl: nobody would signal us
        os._exit(1)


def watch_parent(parent_pid: int | None = None, interval_s: float = 0.5) -> None:
    """End this process (SIGKILL to itself) as soon as `parent_pid` is no longer its parent.

    A daemon thread polls getppid(): a dead parent's children are re-parented (to init or a
    subreaper), so the value changes. Used as the process pool's initializer and, through
    NEUCOV_PARENT_PID, by Dask's worker processes when they import `flows`.
    """
    parent_pid = parent_pid or os.getppid()

    def loop() -> None:
        while os.getppid() == parent_pid:
            time.sleep(interval_s)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=loop, name="neucov-watch-parent", daemon=True).start()


def watch_parent_from_env() -> bool:
    """At import of `flows` in a descendant of a neucov command: die with its parent (and so,
    link by link, with the command). True when this process is such a descendant."""
    pid = os.environ.get(PARENT_ENV)
    if not (pid and pid.isdigit()) or int(pid) == os.getpid():
        return False
    watch_parent(os.getppid())
    return True


# -- the tracking server ------------------------------------------------------------------------


def _probe(url: str, timeout_s: float) -> tuple[int | None, str]:
    """(HTTP status or None, what happened) of one GET."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as resp:
            return resp.status, f"HTTP {resp.status}"
    except urllib.error.HTTPError as exc:
        return exc.code, f"HTTP {exc.code}"
    except (OSError, ValueError) as exc:
        reason = getattr(exc, "reason", exc)
        timed_out = isinstance(reason, TimeoutError) or isinstance(exc, TimeoutError)
        return None, (
            f"no answer within {timeout_s:.0f} s"
            if timed_out
            else f"{type(reason).__name__}: {reason}"
        )


def check_tracking_server(uri: str, timeout_s: float = 5.0, attempts: int = 2) -> None:
    """For an http(s) tracking URI: GET /health, then one API call (the Default experiment by
    name), `attempts` times with `timeout_s` each; a ConfigError naming the URI and what happened
    when the server does not answer, or answers /health but fails API calls (HTTP 5xx: a server
    whose backend store is down). A local SQLite store needs no check. At most
    2 * attempts * timeout_s + 1 s."""
    from neucov.errors import ConfigError

    if not uri.startswith(("http://", "https://")):
        return
    base = uri.rstrip("/")
    problem = ""
    for attempt in range(attempts):
        status, problem = _probe(base + "/health", timeout_s)
        if status in (401, 403):  # up, but asks for credentials: MLflow will send them
            return
        if status == 200:
            # 4xx (404: no Default experiment) is the API answering; 5xx is the API failing.
            api = f"{base}/api/2.0/mlflow/experiments/get-by-name?experiment_name=Default"
            status, problem = _probe(api, timeout_s)
            if status is not None and status < 500:
                return
            problem = f"/health answers but the API does not ({problem} from {api})"
        if attempt + 1 < attempts:
            time.sleep(1.0)
    error = ConfigError(
        f"MLflow tracking server {uri} is not reachable ({problem}); start it, or set "
        "MLFLOW_TRACKING_URI to a running server or to sqlite:///PATH for a local store"
    )
    error.problem = problem  # type: ignore[attr-defined]  # what `neucov doctor` shows
    raise error


def check_prefect_api(api_url: str, timeout_s: float = 5.0) -> None:
    """GET {api_url}/health once; a ConfigError naming the URL when the server does not answer
    (a dead PREFECT_API_URL would otherwise fail deep inside the first flow run)."""
    from neucov.errors import ConfigError

    status, problem = _probe(api_url.rstrip("/") + "/health", timeout_s)
    if status not in (200, 401, 403):  # 401/403: up, and the client sends the credentials
        raise ConfigError(
            f"PREFECT_API_URL {api_url} does not answer ({problem}); start the server "
            "(`prefect server start`), or unset PREFECT_API_URL for a temporary one per command"
        )


# -- one temporary Prefect server per command ---------------------------------------------------


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _healthy(api_url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url}/health", timeout=2) as resp:
            return resp.status == 200
    except OSError:
        return False


def start_server(log_path: Path) -> tuple[subprocess.Popen, str]:
    """Start a Prefect API server (uvicorn, in ephemeral mode, no UI, no analytics) on a free
    loopback port as a child that dies with this process; return it and its API URL once it
    answers. Raises RuntimeError naming the log when it does not start."""
    import importlib.util

    # Not `import prefect`: Prefect reads PREFECT_API_URL at import, which must come after this.
    prefect_dir = Path(importlib.util.find_spec("prefect").origin).parent
    timeout_s = float(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120"))
    for _attempt in range(3):  # another process may take the free port before uvicorn binds it
        port = _free_port()
        api_url = f"http://127.0.0.1:{port}/api"
        env = {
            **os.environ,
            "PREFECT_UI_ENABLED": "0",
            "PREFECT__SERVER_EPHEMERAL": "1",
            "PREFECT__SERVER_FINAL": "1",
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        }
        env.pop("PREFECT_API_URL", None)
        args = [sys.executable, "-m", "uvicorn"]
        args += ["--app-dir", str(prefect_dir.parent)]
        args += ["--factory", "prefect.server.api.server:create_app"]
        args += ["--host", "127.0.0.1", "--port", str(port), "--log-level", "error"]
        args += ["--lifespan", "on"]
        with open(log_path, "ab") as log:
            proc = subprocess.Popen(
                args,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                preexec_fn=functools.partial(_set_pdeathsig, os.getpid()),
            )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            if _healthy(api_url):
                return proc, api_url
            time.sleep(0.25)
        if proc.poll() is None:
            stop_server(proc)
            break
    raise RuntimeError(
        f"the temporary Prefect server did not start within {timeout_s:.0f} s; its log: "
        f"{log_path} (raise PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS, or start "
        "`prefect server start` and set PREFECT_API_URL)"
    )


def stop_server(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


def _drain_prefect_clients() -> None:
    """Send the log lines and events still queued while the server is up (otherwise they are
    sent at interpreter exit, to a stopped server, with an error)."""
    if "prefect" not in sys.modules:
        return
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (APILogWorker, EventsWorker):
        with contextlib.suppress(Exception):
            worker.drain_all(timeout=10, at_exit=False)


@contextlib.contextmanager
def temporary_server() -> Iterator[str]:
    """PREFECT_API_URL for the command: the user's server when set, else one temporary server
    that every flow and worker process of this command shares. Children started meanwhile die
    with this process (NEUCOV_PARENT_PID)."""
    os.environ[PARENT_ENV] = str(os.getpid())
    if os.environ.get("PREFECT_API_URL"):
        check_prefect_api(os.environ["PREFECT_API_URL"])
        yield os.environ["PREFECT_API_URL"]
        return
    log_path = Path(tempfile.gettempdir()) / f"neucov-prefect-server-{os.getpid()}.log"
    t0 = time.perf_counter()
    proc, api_url = start_server(log_path)
    logging.getLogger("neucov.runtime").info(
        "temporary Prefect server %s (started in %.1f s; log %s)",
        api_url,
        time.perf_counter() - t0,
        log_path,
    )
    os.environ["PREFECT_API_URL"] = api_url
    try:
        from prefect.settings import PREFECT_API_URL, temporary_settings

        with temporary_settings(updates={PREFECT_API_URL: api_url}):
            yield api_url
    finally:
        _drain_prefect_clients()
        os.environ.pop("PREFECT_API_URL", None)
        stop_server(proc)
        with contextlib.suppress(OSError):
            log_path.unlink()
