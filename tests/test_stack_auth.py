"""The compose stack's credentials against the real programs, without Docker: each program gets
the variables docker/compose.yaml gives its service (the /run/secrets/ paths pointed at files
that docker/make-secrets.sh and docker/make-certs.sh made), and is started through
docker/with-secrets.sh where the compose file starts it so.

- with-secrets.sh exports NAME from NAME_FILE, leaves Dask's *_FILE paths alone, keeps the
  secret off argv, and refuses an unreadable file;
- `mlflow server --app-name basic-auth` refuses anonymous requests and wrong passwords and
  serves MlflowClient with the admin credentials from the secret file;
- `prefect server start` with the API auth string refuses requests without it and serves a
  Prefect client that has it; Prefect assembles its database URL from the compose parts;
- a `dask scheduler` and `dask worker` on tls:// serve neucov's Dask task runner holding the
  client certificate, and refuse plain tcp://, a client without a certificate and a client
  whose certificate another CA signed;
- a real Postgres whose superuser password is the secret file: docker/initdb makes MLflow's two
  databases, libpq logs in to MLflow's credential-free URIs with PGUSER and the file-sourced
  PGPASSWORD, and Prefect's assembled URL logs in with asyncpg.
"""

from __future__ import annotations

import base64
import contextlib
import glob
import json
import os
import re
import shutil
import socket
import ssl
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from urllib.parse import urlsplit

import pytest
from service_utils import descendants, free_port, start_group, stop_tree, tail
from test_compose import (
    ENV_EXAMPLE,
    WRAPPER,
    copy_docker_dir,
    environment,
    interpolate,
    load_compose,
    make_secret_files,
    option,
    program,
    read_env_file,
    secret_ref,
)
from test_services_prefect import running_prefect_server

REPO = Path(__file__).resolve().parents[1]
START_S = 120  # MLflow's basic-auth server: about 20 s on an idle 2-core machine


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """A copy of docker/ with the secret files and certificates made by its scripts, and the
    compose mapping with env.example's settings substituted."""
    work = copy_docker_dir(tmp_path_factory.mktemp("stack"))
    make_secret_files(work)
    compose = interpolate(load_compose(), read_env_file(ENV_EXAMPLE))
    return work, compose


def service_env(stack, service: str, keep=lambda key: True) -> dict[str, str]:
    """This process's environment without MLflow, Prefect and Dask settings, plus the variables
    compose gives `service` (those `keep` accepts), /run/secrets/<name> pointed at the file the
    scripts made for that secret."""
    work, compose = stack
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "PREFECT_", "DASK_"))
    }
    env["SECRETS_DIR"] = str(work)  # with-secrets.sh: the copy stands in for /run/secrets
    for key, value in environment(compose["services"][service]).items():
        if keep(key):
            ref = secret_ref(value)
            env[key] = str(work / compose["secrets"][ref]["file"]) if ref else value
    return env


def secret(stack, name: str) -> str:
    work, compose = stack
    return (work / compose["secrets"][name]["file"]).read_text().strip()


def wrapper(stack) -> list[str]:
    """The compose entrypoint prefix with the script's path in the copy of docker/."""
    return [WRAPPER[0], str(stack[0] / Path(WRAPPER[1]).name)]


def http_status(url: str, auth: str | None = None, body: bytes | None = None) -> int:
    headers = {"Content-Type": "application/json"}
    if auth is not None:
        headers["Authorization"] = "Basic " + base64.b64encode(auth.encode()).decode()
    request = urllib.request.Request(url, data=body, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status
    except urllib.error.HTTPError as exc:
        return exc.code


def wait_listening(url: str, proc: subprocess.Popen, log: Path, timeout_s: float = START_S):
    """Until `url` answers HTTP at all (any status: the API may require credentials)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"{proc.args[:4]} exited with {proc.returncode}:\n{tail(log)}"
        try:
            http_status(url)
            return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            time.sleep(0.5)
    raise AssertionError(f"{url} did not answer within {timeout_s} s:\n{tail(log)}")


def run_python(code: str, env: dict[str, str], launcher: list[str], timeout_s: float = 90):
    return subprocess.run(
        [*launcher, sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=REPO,
    )


def tree_cmdlines(proc: subprocess.Popen) -> str:
    """The command lines of `proc` and every process below it, as `ps` shows them."""
    text = []
    for pid in {proc.pid} | descendants(proc.pid):
        with contextlib.suppress(OSError):
            text.append(Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode())
    return "\n".join(text)


# -- with-secrets.sh ----------------------------------------------------------------------------

PROBE = (
    "import json, os; print(json.dumps({'env': dict(os.environ), 'pid': os.getpid(),"
    " 'argv': open('/proc/self/cmdline').read()}))"
)


def test_with_secrets_exports_the_file_and_keeps_it_off_argv(tmp_path):
    path = tmp_path / "token"
    path.write_text("s3cr3t value\n")
    env = {
        "PATH": os.environ["PATH"],
        "SECRETS_DIR": str(tmp_path),
        "API_TOKEN_FILE": str(path),
        "DASK_DISTRIBUTED__COMM__TLS__CA_FILE": str(tmp_path / "ca.pem"),
        # a *_FILE outside the secrets folder (a CA bundle of some tool): not a secret
        "TOOL_CA_CERTS_FILE": "/etc/ssl/certs/ca-certificates.crt",
    }
    script = str(REPO / "docker" / "with-secrets.sh")
    proc = subprocess.Popen(
        ["sh", script, sys.executable, "-c", PROBE], env=env, stdout=subprocess.PIPE, text=True
    )
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0
    seen = json.loads(out)
    assert seen["env"]["API_TOKEN"] == "s3cr3t value"  # the trailing newline is not part of it
    assert "API_TOKEN_FILE" not in seen["env"]
    # Dask reads its *_FILE settings as paths: untouched.
    assert seen["env"]["DASK_DISTRIBUTED__COMM__TLS__CA_FILE"] == str(tmp_path / "ca.pem")
    assert "DASK_DISTRIBUTED__COMM__TLS__CA" not in seen["env"]
    assert seen["env"]["TOOL_CA_CERTS_FILE"] == env["TOOL_CA_CERTS_FILE"]
    assert "TOOL_CA_CERTS" not in seen["env"]
    assert "s3cr3t" not in seen["argv"]
    # exec: the program replaced the shell, nothing else holds the value in its arguments.
    assert seen["pid"] == proc.pid


@pytest.mark.parametrize(
    "extra, code",
    [
        ({"API_TOKEN_FILE": "TMP/missing"}, 66),
        ({"API_TOKEN_FILE": "TOKEN_PATH", "API_TOKEN": "also set"}, 64),
    ],
)
def test_with_secrets_refuses_a_missing_file_or_a_second_value(tmp_path, extra, code):
    token = tmp_path / "token"
    token.write_text("x\n")
    marker = tmp_path / "ran"
    env = {"PATH": os.environ["PATH"], "SECRETS_DIR": str(tmp_path)}
    env.update(
        {
            k: v.replace("TOKEN_PATH", str(token)).replace("TMP", str(tmp_path))
            for k, v in extra.items()
        }
    )
    run = subprocess.run(
        ["sh", str(REPO / "docker" / "with-secrets.sh"), "touch", str(marker)],
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert (run.returncode, marker.exists()) == (code, False), run.stderr
    assert "API_TOKEN" in run.stderr


# -- MLflow basic auth --------------------------------------------------------------------------

MLFLOW_CLIENT = """
import json, os, tempfile, mlflow
client = mlflow.MlflowClient()
experiment_id = client.create_experiment("auth-probe")
run = client.create_run(experiment_id)
client.log_metric(run.info.run_id, "kl", 0.25)
with tempfile.TemporaryDirectory() as d:
    path = os.path.join(d, "model.txt")
    open(path, "w").write("weights")
    client.log_artifact(run.info.run_id, path)
with tempfile.TemporaryDirectory() as d:  # read back over HTTP, as a remote client would
    got = open(mlflow.artifacts.download_artifacts(
        run_id=run.info.run_id, artifact_path="model.txt", dst_path=d)).read()
info = client.get_run(run.info.run_id).info
print(json.dumps({"metrics": client.get_run(run.info.run_id).data.metrics,
                  "artifact_uri": info.artifact_uri, "artifact": got}))
"""

NOT_ADMIN = """
import os
from mlflow.exceptions import MlflowException
from mlflow.server import get_app_client
try:
    client = get_app_client("basic-auth", tracking_uri=os.environ["MLFLOW_TRACKING_URI"])
    client.create_user("intruder", "intruder-password-1")
except MlflowException as exc:
    print("refused", "403" if "error code 403" in str(exc) else str(exc))
"""


@pytest.mark.services
def test_mlflow_basic_auth_refuses_anonymous_and_serves_the_admin_from_the_file(stack, tmp_path):
    pytest.importorskip("flask_wtf", reason="pip install 'neucov[auth]'")
    _, compose = stack
    svc = compose["services"]["mlflow"]
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    # The shipped auth config with the user store in SQLite instead of the stack's Postgres.
    ini = tmp_path / "basic_auth.ini"
    text = (REPO / "docker" / "mlflow-auth.ini").read_text()
    ini.write_text(
        text.replace("postgresql://postgres:5432/mlflow_auth", f"sqlite:///{tmp_path}/a.db")
    )
    env = service_env(stack, "mlflow")
    env.update(
        MLFLOW_BACKEND_STORE_URI=f"sqlite:///{tmp_path / 'mlflow.db'}",
        MLFLOW_AUTH_CONFIG_PATH=str(ini),
        # No job runner (six huey consumers): it has nothing to do with auth and slows the start.
        MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false",
    )
    local = {"--host", "--port", "--artifacts-destination", "--allowed-hosts"}
    args = [a for a in program(svc)[1:] if a.split("=")[0] not in local]
    args += ["--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    args += ["--artifacts-destination", str(tmp_path / "artifacts")]
    args += ["--allowed-hosts", f"127.0.0.1:{port}"]
    assert "--app-name=basic-auth" in args
    log = tmp_path / "mlflow.log"
    proc = start_group([*wrapper(stack), sys.executable, "-m", "mlflow", *args], env, tmp_path, log)
    try:
        search = f"{url}/api/2.0/mlflow/experiments/search?max_results=1"
        wait_listening(search, proc, log)
        admin = environment(svc)["MLFLOW_AUTH_ADMIN_USERNAME"]
        password = secret(stack, "mlflow_admin_password")
        assert http_status(search) == 401, tail(log)
        assert http_status(search, f"{admin}:wrong-password") == 401
        assert http_status(search, f"{admin}:{password}") == 200
        # mlflow-users, as compose runs it (twice: a restart of the stack), makes the worker.
        users_env = service_env(stack, "mlflow-users")
        users_env["MLFLOW_TRACKING_URI"] = url
        script = str(REPO / "docker" / "mlflow-users.py")
        for _ in range(2):
            made = subprocess.run(
                [*wrapper(stack), sys.executable, script],
                env=users_env,
                capture_output=True,
                text=True,
                timeout=90,
            )
            assert made.returncode == 0, made.stderr[-3000:] + tail(log)
        worker = environment(compose["services"]["mlflow-users"])["MLFLOW_WORKER_USER"]
        assert worker != admin
        assert http_status(search, f"{worker}:{secret(stack, 'mlflow_worker_password')}") == 200
        assert http_status(search, f"{worker}:{password}") == 401  # not the admin's password
        # A client as the stack runs one: the worker's variables, through with-secrets.sh; its
        # artifacts go to the server and come back over HTTP (mlflow-artifacts:/).
        client_env = service_env(stack, "prefect-worker", lambda k: k.startswith("MLFLOW_"))
        client_env["MLFLOW_TRACKING_URI"] = url
        run = run_python(MLFLOW_CLIENT, client_env, wrapper(stack))
        assert run.returncode == 0, run.stderr[-3000:] + tail(log)
        got = json.loads(run.stdout.strip().splitlines()[-1])
        assert got["metrics"] == {"kl": 0.25} and got["artifact"] == "weights"
        assert got["artifact_uri"].startswith("mlflow-artifacts:/"), got
        assert list((tmp_path / "artifacts").rglob("model.txt"))  # stored by the server
        # The worker is no admin: it cannot make users.
        run = run_python(NOT_ADMIN, client_env, wrapper(stack))
        assert run.returncode == 0 and run.stdout.split() == ["refused", "403"], (
            run.stdout + run.stderr[-2000:]
        )
        # The secrets reached the server through its environment, not its command line.
        cmdlines = tree_cmdlines(proc)
        assert "basic-auth" in cmdlines
        assert password not in cmdlines
        assert secret(stack, "mlflow_flask_secret_key") not in cmdlines
    finally:
        left = stop_tree(proc)
    assert not left, f"mlflow server processes left behind: {sorted(left)}"


# -- Prefect API auth string --------------------------------------------------------------------

PREFECT_CLIENT = """
import asyncio
from prefect.client.orchestration import get_client

async def main():
    async with get_client() as client:
        await client.create_flow_from_name("auth-probe")
        print(sorted(f.name for f in await client.read_flows()))

asyncio.run(main())
"""


@pytest.mark.services
def test_prefect_server_refuses_requests_without_the_auth_string(stack, tmp_path):
    auth_string = secret(stack, "prefect_api_auth_string")
    server_env = service_env(stack, "prefect-server", lambda k: k.startswith("PREFECT_SERVER_API"))
    server_env = {
        k: v
        for k, v in server_env.items()
        if k.startswith("PREFECT_SERVER_API") or k == "SECRETS_DIR"
    }
    assert set(server_env) == {"PREFECT_SERVER_API_AUTH_STRING_FILE", "SECRETS_DIR"}
    with running_prefect_server(tmp_path, server_env, wrapper(stack)) as api_url:
        flows = f"{api_url}/flows/filter"
        assert http_status(flows, body=b"{}") == 401
        assert http_status(flows, "prefect:wrong", body=b"{}") == 401
        assert http_status(flows, auth_string, body=b"{}") == 200
        # A client as the stack runs one: the worker's variables, through with-secrets.sh.
        client_env = service_env(stack, "prefect-worker", lambda k: k.startswith("PREFECT_"))
        client_env.update(PREFECT_API_URL=api_url, PREFECT_HOME=str(tmp_path / "client"))
        run = run_python(PREFECT_CLIENT, client_env, wrapper(stack))
        assert run.returncode == 0, run.stderr[-3000:]
        assert "auth-probe" in run.stdout


def test_prefect_builds_its_database_url_from_the_compose_parts(stack):
    env = service_env(stack, "prefect-server")
    code = (
        "from prefect.settings import get_current_settings as s; "
        "print(s().server.database.connection_url.get_secret_value())"
    )
    run = run_python(code, env, wrapper(stack), timeout_s=60)
    assert run.returncode == 0, run.stderr[-3000:]
    url = urlsplit(run.stdout.strip().splitlines()[-1])
    settings = read_env_file(ENV_EXAMPLE)
    assert (url.scheme, url.hostname, url.port) == ("postgresql+asyncpg", "postgres", 5432)
    assert (url.username, url.path) == (settings["PREFECT_DB_USER"], f"/{settings['PREFECT_DB']}")
    assert url.password == secret(stack, "prefect_db_password")
    assert url.username != settings["POSTGRES_USER"]


# -- Dask over TLS ------------------------------------------------------------------------------

DASK_CLIENT = """
import sys
from neucov.config import GenerationConfig
from neucov.flows.runners import make_task_runner

runner = make_task_runner(GenerationConfig(task_runner="dask", dask_address=sys.argv[1]))
with runner:
    client = runner.client
    client.wait_for_workers(1, timeout=60)
    print(client.submit(sum, [40, 2]).result(timeout=60))
"""


def _refused(address: str, security) -> bool:
    from distributed import Client

    try:
        Client(address, security=security, timeout="3s").close()
    except (OSError, TimeoutError):
        return True
    return False


def _handshake_refused(port: int, ca_file: Path) -> bool:
    """A TLS connection that trusts the stack's CA but shows no certificate of its own: the
    scheduler must end it (TLS 1.3 reports the missing certificate at the first read)."""
    context = ssl.create_default_context(cafile=str(ca_file))
    context.check_hostname = False
    try:
        with (
            socket.create_connection(("127.0.0.1", port), timeout=10) as raw,
            context.wrap_socket(raw) as conn,
        ):
            conn.sendall(b"\0" * 8)
            return conn.recv(1) == b""
    except ssl.SSLError:
        return True


def test_dask_cluster_serves_tls_clients_and_refuses_the_others(stack, tmp_path):
    pytest.importorskip("distributed")
    work, compose = stack
    dask = [sys.executable, "-m", "dask"]  # the `dask` command, without relying on its script
    port = free_port()
    scheduler_args = program(compose["services"]["dask-scheduler"])
    protocol = option(scheduler_args, "--protocol")
    address = f"{protocol}://127.0.0.1:{port}"
    assert urlsplit(program(compose["services"]["dask-worker"])[2]).scheme == protocol == "tls"
    procs = []
    try:
        args = [*dask, "scheduler", "--host", "127.0.0.1", "--port", str(port)]
        args += ["--protocol", protocol, "--no-dashboard"]
        log = tmp_path / "scheduler.log"
        procs.append((start_group(args, service_env(stack, "dask-scheduler"), tmp_path, log), log))
        args = [*wrapper(stack), *dask, "worker", address, "--host", "127.0.0.1"]
        args += ["--nthreads", "1", "--no-nanny", "--no-dashboard"]
        log = tmp_path / "worker.log"
        procs.append((start_group(args, service_env(stack, "dask-worker"), tmp_path, log), log))
        # neucov's task runner, as a flow run of the Prefect worker starts it.
        client_env = service_env(stack, "prefect-worker")
        run = subprocess.run(
            [*wrapper(stack), sys.executable, "-c", DASK_CLIENT, address],
            env=client_env,
            capture_output=True,
            text=True,
            timeout=120,
            cwd=REPO,
        )
        logs = "".join(tail(log) for _, log in procs)
        assert run.returncode == 0, run.stderr[-3000:] + logs
        assert run.stdout.strip().splitlines()[-1] == "42"
        # Refused: plain TCP, TLS without a client certificate, a certificate of another CA.
        from distributed.security import Security

        certs = work / "certs"
        other = tmp_path / "other-ca"
        subprocess.run(["sh", str(work / "make-certs.sh"), str(other)], check=True, timeout=60)
        assert _refused(f"tcp://127.0.0.1:{port}", Security())
        assert _handshake_refused(port, certs / "ca.pem")
        foreign = Security(
            tls_ca_file=str(certs / "ca.pem"),
            tls_client_cert=str(other / "client.pem"),
            tls_client_key=str(other / "client-key.pem"),
            require_encryption=True,
        )
        assert _refused(address, foreign)
        # The same in-process client with the stack's client certificate gets in: the refusals
        # above are the scheduler's, not this process's.
        own = Security(
            tls_ca_file=str(certs / "ca.pem"),
            tls_client_cert=str(certs / "client.pem"),
            tls_client_key=str(certs / "client-key.pem"),
            require_encryption=True,
        )
        assert not _refused(address, own)
    finally:
        left = set()
        for proc, _ in reversed(procs):
            left |= stop_tree(proc)
    assert not left, f"dask processes left behind: {sorted(left)}"


# -- Postgres with the password file -----------------------------------------------------------


def _postgres_bin() -> Path | None:
    for folder in [*os.environ["PATH"].split(os.pathsep), *glob.glob("/usr/lib/postgresql/*/bin")]:
        if (Path(folder) / "postgres").is_file() and (Path(folder) / "initdb").is_file():
            return Path(folder)
    return None


@pytest.fixture
def postgres(stack):
    """A real Postgres on a free port whose superuser is POSTGRES_USER with the password from
    the secret file (what the image's entrypoint does with POSTGRES_PASSWORD_FILE), with the
    databases and roles the entrypoint (POSTGRES_DB) and docker/initdb make; yields its port."""
    bin_dir = _postgres_bin()
    if bin_dir is None or not shutil.which("psql"):
        pytest.skip("needs the postgres server binaries and psql")
    work, compose = stack
    pg_env = environment(compose["services"]["postgres"])
    # Postgres refuses to run as root; the folder must be the server user's.
    as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    root = Path(tempfile.mkdtemp(prefix="neucov-pg-"))
    pwfile = root / "pw"
    shutil.copy(work / compose["secrets"]["postgres_password"]["file"], pwfile)
    if as_user:
        shutil.chown(root, "postgres")
        shutil.chown(pwfile, "postgres")
    port = free_port()
    log = root / "postgres.log"
    proc = None
    try:
        initdb = [*as_user, str(bin_dir / "initdb"), "-D", str(root / "data")]
        initdb += ["-U", pg_env["POSTGRES_USER"], f"--pwfile={pwfile}", "--auth=scram-sha-256"]
        subprocess.run(initdb, check=True, capture_output=True, timeout=120)
        args = [*as_user, str(bin_dir / "postgres"), "-D", str(root / "data")]
        args += ["-h", "127.0.0.1", "-p", str(port), "-k", str(root)]
        proc = start_group(args, dict(os.environ), root, log)
        admin = {
            **os.environ,
            "PGHOST": "127.0.0.1",
            "PGPORT": str(port),
            "PGUSER": pg_env["POSTGRES_USER"],
            "PGPASSWORD": secret(stack, "postgres_password"),
        }
        deadline = time.monotonic() + 60
        while subprocess.run(["pg_isready", "-q"], env=admin).returncode != 0:
            assert proc.poll() is None and time.monotonic() < deadline, tail(log)
            time.sleep(0.5)
        if pg_env["POSTGRES_DB"] != "postgres":  # the entrypoint makes POSTGRES_DB
            create = f"CREATE DATABASE {pg_env['POSTGRES_DB']};"
            subprocess.run(["psql", "-d", "postgres", "-c", create], env=admin, check=True)
        script_env = {**service_env(stack, "postgres"), **admin}  # secret paths -> the files
        for script in sorted((work / "initdb").glob("*.sh")):
            run = subprocess.run(
                ["bash", str(script)], env=script_env, capture_output=True, text=True
            )
            assert run.returncode == 0, f"{script.name}: {run.stderr}"
        yield port
    finally:
        left = stop_tree(proc) if proc is not None else set()
        shutil.rmtree(root, ignore_errors=True)
    assert not left, f"postgres processes left behind: {sorted(left)}"


PSQL_WHO = ["psql", "-At", "-c", "SELECT current_user || ' ' || current_database()"]


def test_mlflow_and_prefect_reach_postgres_with_only_the_password_file(stack, postgres):
    """MLflow's two URIs name neither user nor password: libpq (psycopg2's, psql's) takes them
    from PGUSER and the PGPASSWORD that with-secrets.sh exports; Prefect's assembled URL logs in
    with asyncpg. Each logs in as its own role (not the superuser) and reaches its database the
    init script made, and only that one: neither role can connect to the other's database, and
    the init script kept the passwords off psql's command line."""
    pytest.importorskip("asyncpg")
    work, compose = stack
    settings = read_env_file(ENV_EXAMPLE)
    here = f"127.0.0.1:{postgres}"
    mlflow_env = service_env(stack, "mlflow", lambda k: k.startswith("PG"))
    ini = (work / "mlflow-auth.ini").read_text()
    auth_uri = re.search(r"^database_uri = (\S+)", ini, re.M)[1]
    for uri in (environment(compose["services"]["mlflow"])["MLFLOW_BACKEND_STORE_URI"], auth_uri):
        local = uri.replace("postgres:5432", here)
        run = subprocess.run(
            [*wrapper(stack), *PSQL_WHO, local], env=mlflow_env, capture_output=True, text=True
        )
        assert run.returncode == 0, f"{local}: {run.stderr}"
        assert run.stdout.split() == [settings["MLFLOW_DB_USER"], urlsplit(uri).path.strip("/")]
    # MLflow's role cannot open Prefect's database, nor the superuser's maintenance database.
    for other in (settings["PREFECT_DB"], "postgres"):
        run = subprocess.run(
            [*wrapper(stack), *PSQL_WHO, f"postgresql://{here}/{other}"],
            env=mlflow_env,
            capture_output=True,
            text=True,
        )
        assert run.returncode != 0 and "permission denied" in run.stderr, (other, run.stderr)
    # Without the password file libpq has nothing to log in with.
    no_password = {k: v for k, v in mlflow_env.items() if k != "PGPASSWORD_FILE"}
    run = subprocess.run(
        [*PSQL_WHO, f"postgresql://{here}/mlflow"], env=no_password, capture_output=True, text=True
    )
    assert run.returncode != 0
    prefect_env = service_env(stack, "prefect-server")
    prefect_env.update(
        PREFECT_SERVER_DATABASE_HOST="127.0.0.1", PREFECT_SERVER_DATABASE_PORT=str(postgres)
    )
    code = (
        "import asyncio, asyncpg, sys\n"
        "from prefect.settings import get_current_settings\n"
        "url = get_current_settings().server.database.connection_url.get_secret_value()\n"
        "url = url.replace('postgresql+asyncpg', 'postgresql')\n"
        "async def who():\n"
        "    conn = await asyncpg.connect(url)\n"
        "    print(await conn.fetchval(\"SELECT current_user || ' ' || current_database()\"))\n"
        "    await conn.close()\n"
        "    try:\n"
        "        await asyncpg.connect(url.rsplit('/', 1)[0] + '/' + sys.argv[1])\n"
        "    except asyncpg.InsufficientPrivilegeError:\n"
        "        print('refused')\n"
        "asyncio.run(who())\n"
    )
    run = subprocess.run(
        [*wrapper(stack), sys.executable, "-c", code, settings["MLFLOW_DB"]],
        env=prefect_env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.split() == [settings["PREFECT_DB_USER"], settings["PREFECT_DB"], "refused"]
