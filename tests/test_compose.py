"""The Docker stack in docker/, checked without a Docker daemon: services, published ports, the
credential model (secrets only as files under /run/secrets, never interpolated, on a command line
or in a container's configuration; each container mounts only the secrets its variables name),
the clients' credentials for MLflow and Prefect, Dask's TLS, pinned images, the MLflow auth config
(with MLflow's own parsers), service URLs, builds and Dockerfiles, the env file, the scripts that
make the secret files; plus `docker compose config` where the compose plugin is installed.

The checks are functions of a compose mapping, so each one is also shown to reject a broken
variant of the file (a check that cannot fail proves nothing). tests/test_stack_auth.py runs the
real programs with the variables this file gives them.
"""

from __future__ import annotations

import copy
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
COMPOSE = DOCKER / "compose.yaml"
ENV_EXAMPLE = DOCKER / "env.example"
STACK = {
    "postgres",
    "prefect-server",
    "prefect-worker",
    "mlflow",
    "mlflow-users",
    "dask-scheduler",
    "dask-worker",
}
BIND = "${BIND_ADDRESS:-127.0.0.1}"
SECRET_NAME = re.compile(r"(PASSWORD|SECRET|TOKEN|API_KEY|ACCESS_KEY|AUTH_STRING)", re.IGNORECASE)
RUN_SECRETS = "/run/secrets/"
# The entrypoint prefix and mount of docker/with-secrets.sh (NAME from NAME_FILE, then exec).
WRAPPER = ["sh", "/opt/with-secrets.sh"]
WRAPPER_MOUNT = "./with-secrets.sh:/opt/with-secrets.sh:ro"
TLS = "DASK_DISTRIBUTED__COMM__TLS__"
# Who talks to the Dask scheduler, as what: the flow runs of the Prefect worker are its clients.
DASK_ROLES = {"dask-scheduler": "SCHEDULER", "dask-worker": "WORKER", "prefect-worker": "CLIENT"}
# ${NAME}, ${NAME:-default}, ${NAME-default}, ${NAME:?error}, ${NAME:+alt}, or bare $NAME.
VAR = re.compile(
    r"\$(?:\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<op>:?[-?+])?(?P<arg>[^}]*)\}"
    r"|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))"
)
CREDENTIAL_IN_URL = re.compile(r"://[^:/@\s]+:[^@/\s]+@")


# -- reading the files --------------------------------------------------------------------------


def load_compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())  # resolves the x-neucov anchor and `<<` merges


def read_env_file(path: Path) -> dict[str, str]:
    values = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            values[key.strip()] = value.strip()
    return values


def variables(text: str) -> dict[str, str | None]:
    """Variables that compose interpolates in `text` -> their inline default (None: none)."""
    found: dict[str, str | None] = {}
    for m in VAR.finditer(text.replace("$$", "")):  # $$ is a literal dollar
        name = m["name"] or m["bare"]
        default = m["arg"] if m["op"] in (":-", "-") else None
        found.setdefault(name, default)
    return found


def interpolate(value, env: dict[str, str]):
    """Compose's variable substitution over a loaded mapping (strings only)."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        name, op, arg = m["name"] or m["bare"], m["op"], m["arg"]
        is_set, non_empty = name in env, bool(env.get(name))
        if op == ":-":
            return env[name] if non_empty else arg
        if op == "-":
            return env[name] if is_set else arg
        if op in (":?", "?") and not (non_empty if op == ":?" else is_set):
            raise KeyError(f"{name}: {arg}")
        if op == ":+":
            return arg if non_empty else ""
        if op == "+":
            return arg if is_set else ""
        return env.get(name, "")

    return VAR.sub(sub, value.replace("$$", "\0")).replace("\0", "$")


def environment(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.partition("=")[::2] for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


def command(service: dict) -> list[str]:
    parts = []
    for key in ("entrypoint", "command"):
        value = service.get(key) or []
        parts += value.split() if isinstance(value, str) else [str(v) for v in value]
    return parts


def program(service: dict) -> list[str]:
    """The command the container runs, after the with-secrets.sh prefix."""
    args = command(service)
    return args[len(WRAPPER) :] if args[: len(WRAPPER)] == WRAPPER else args


def option(args: list[str], name: str) -> str | None:
    for i, arg in enumerate(args):
        if arg.startswith(f"{name}="):
            return arg.split("=", 1)[1]
        if arg == name and i + 1 < len(args):
            return args[i + 1]
    return None


def mounted_secrets(service: dict) -> set[str]:
    return {s if isinstance(s, str) else s["source"] for s in service.get("secrets") or []}


def secret_ref(value: str | None) -> str | None:
    """The secret a variable's value names (/run/secrets/<name>), or None."""
    if value and value.startswith(RUN_SECRETS):
        return value[len(RUN_SECRETS) :]
    return None


# -- the checks ---------------------------------------------------------------------------------


def port_problems(services: dict) -> list[str]:
    """Every published port must name the host interface ${BIND_ADDRESS:-127.0.0.1}."""
    problems = []
    for name, svc in services.items():
        if svc.get("network_mode") == "host":
            problems.append(f"{name}: network_mode host publishes every port on every interface")
        for entry in svc.get("ports") or []:
            if isinstance(entry, dict):
                if entry.get("host_ip") != BIND:
                    problems.append(f"{name}: port {entry} has host_ip {entry.get('host_ip')!r}")
            elif not str(entry).startswith(BIND + ":") or str(entry).count(":") < 3:
                problems.append(f"{name}: port {entry!r} is not bound to {BIND}")
    return problems


def interpolation_problems(raw_text: str) -> list[str]:
    """Compose interpolates no secret: a password from the .env file or the shell would land in
    the container's configuration, which `docker inspect` shows."""
    return [
        f"${{{var}}} interpolates a secret into the file"
        for var in variables(raw_text)
        if SECRET_NAME.search(var)
    ]


def secret_problems(compose: dict) -> list[str]:
    """Secrets are files of docker/secrets/ or docker/certs/ declared under `secrets:`; a variable
    with a secret's name is NAME_FILE=/run/secrets/<name>; a service mounts exactly the secrets
    its variables name; no URL holds a user:password."""
    declared = compose.get("secrets") or {}
    problems = [
        f"secret {name}: {spec} is not a file in ./secrets/ or ./certs/"
        for name, spec in declared.items()
        if set(spec) != {"file"} or not str(spec["file"]).startswith(("./secrets/", "./certs/"))
    ]
    for name, svc in compose["services"].items():
        env, mounted = environment(svc), mounted_secrets(svc)
        problems += [
            f"{name}: mounts undeclared secret {s}" for s in sorted(mounted - set(declared))
        ]
        named = set()
        for key, value in env.items():
            ref = secret_ref(value)
            if ref is not None:
                named.add(ref)
                if ref not in mounted:
                    problems.append(f"{name}: {key} names {value}, which {name} does not mount")
            if SECRET_NAME.search(key) and not (key.endswith("_FILE") and ref):
                problems.append(f"{name}: {key} is not a NAME_FILE={RUN_SECRETS}... reference")
        problems += [f"{name}: mounts {s}, which no variable names" for s in mounted - named]
        for text in [*env.values(), *command(svc)]:
            if CREDENTIAL_IN_URL.search(text):
                problems.append(f"{name}: a user:password in {text!r}")
    return problems


SECRET_OPTION = re.compile(r"^--?[\w-]*(password|secret|token|auth-string)[\w-]*(=.+)?$", re.I)


def command_problems(services: dict) -> list[str]:
    """No secret on a command line (`ps` and `docker inspect ... Args` show it): no credentials
    in a URL, no option for a secret, no shell that substitutes a file's content into argv."""
    problems = []
    for name, svc in services.items():
        health = (svc.get("healthcheck") or {}).get("test") or []
        args = command(svc) + ([health] if isinstance(health, str) else [str(a) for a in health])
        for arg in args:
            if CREDENTIAL_IN_URL.search(arg) or SECRET_OPTION.match(arg):
                problems.append(f"{name}: secret on the command line: {arg!r}")
            if "$(" in arg or "`" in arg:
                problems.append(f"{name}: command substitutes a secret into argv: {arg!r}")
    return problems


def wrapper_problems(services: dict) -> list[str]:
    """A service with NAME_FILE=/run/secrets/... variables that its program does not read itself
    (Dask reads its own; postgres's entrypoint reads POSTGRES_*_FILE, its init scripts the files
    they name) runs through with-secrets.sh."""
    problems = []
    initdb_text = "".join(p.read_text() for p in (DOCKER / "initdb").glob("*.sh"))
    for name, svc in services.items():
        postgres = str(svc.get("image", "")).startswith("postgres:")
        needs = [
            key
            for key, value in environment(svc).items()
            if key.endswith("_FILE")
            and secret_ref(value)
            and not key.startswith("DASK_")
            and not (postgres and (key.startswith("POSTGRES_") or key in initdb_text))
        ]
        if not needs:
            continue
        if command(svc)[: len(WRAPPER)] != WRAPPER:
            problems.append(f"{name}: {needs} need the entrypoint {WRAPPER}")
        if WRAPPER_MOUNT not in (svc.get("volumes") or []):
            problems.append(f"{name}: does not mount {WRAPPER_MOUNT}")
    return problems


def client_problems(services: dict) -> list[str]:
    """The servers require credentials (MLflow's basic-auth app, Prefect's API auth string) and
    every client of them carries the ones the server checks: the same secret files."""
    problems = []
    mlflow_env, prefect_env = (
        environment(services["mlflow"]),
        environment(services["prefect-server"]),
    )
    if option(program(services["mlflow"]), "--app-name") != "basic-auth":
        problems.append("mlflow: not started with --app-name basic-auth")
    auth_string = secret_ref(prefect_env.get("PREFECT_SERVER_API_AUTH_STRING_FILE"))
    admin_password = secret_ref(mlflow_env.get("MLFLOW_AUTH_ADMIN_PASSWORD_FILE"))
    admin_user = mlflow_env.get("MLFLOW_AUTH_ADMIN_USERNAME")
    if auth_string is None:
        problems.append("prefect-server: no PREFECT_SERVER_API_AUTH_STRING_FILE")
    if admin_password is None or not admin_user:
        problems.append("mlflow: no admin user and password file")
    # mlflow-users makes, as the admin, the one non-admin user every flow run logs as.
    users_env = environment(services.get("mlflow-users", {}))
    worker_user = users_env.get("MLFLOW_WORKER_USER")
    worker_password = secret_ref(users_env.get("MLFLOW_WORKER_PASSWORD_FILE"))
    if (
        users_env.get("MLFLOW_TRACKING_USERNAME") != admin_user
        or secret_ref(users_env.get("MLFLOW_TRACKING_PASSWORD_FILE")) != admin_password
    ):
        problems.append("mlflow-users: does not sign in as the admin")
    if not worker_user or worker_user == admin_user or worker_password in (None, admin_password):
        problems.append("mlflow-users: no worker user of its own name and password file")
    for name, svc in services.items():
        env = environment(svc)
        if "PREFECT_API_URL" in env and (
            auth_string is None
            or secret_ref(env.get("PREFECT_API_AUTH_STRING_FILE")) != auth_string
        ):
            problems.append(f"{name}: PREFECT_API_AUTH_STRING_FILE is not the server's string")
        if (
            "MLFLOW_TRACKING_URI" in env
            and name != "mlflow-users"
            and (
                not worker_user
                or env.get("MLFLOW_TRACKING_USERNAME") != worker_user
                or worker_password is None
                or secret_ref(env.get("MLFLOW_TRACKING_PASSWORD_FILE")) != worker_password
            )
        ):
            problems.append(f"{name}: MLFLOW_TRACKING_USERNAME/PASSWORD_FILE are not a user's")
        if name not in ("mlflow", "mlflow-users") and "mlflow_admin_password" in mounted_secrets(
            svc
        ):
            problems.append(f"{name}: holds the MLflow admin password")
    return problems


def dask_problems(services: dict) -> list[str]:
    """Scheduler, workers and clients speak tls:// only, each with the CA and its own role's
    certificate and key, and refuse unencrypted peers; every Dask address is tls://."""
    problems = []
    if option(program(services["dask-scheduler"]), "--protocol") != "tls":
        problems.append("dask-scheduler: not started with --protocol tls")
    for name, svc in services.items():
        env = environment(svc)
        for text in [*env.values(), *command(svc)]:
            for scheme in re.findall(r"\b([a-z]+)://dask-scheduler\b", text):
                if scheme != "tls":
                    problems.append(f"{name}: {scheme}:// address of the scheduler in {text!r}")
        role = DASK_ROLES.get(name)
        if role is None:
            if any(k.startswith("DASK_") for k in env):
                problems.append(f"{name}: Dask settings on a service outside the cluster")
            continue
        if env.get("DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION", "").lower() != "true":
            problems.append(f"{name}: DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION is not True")
        wanted = {f"{TLS}CA_FILE", f"{TLS}{role}__CERT", f"{TLS}{role}__KEY"}
        present = {k for k in env if k.startswith(TLS)}
        problems += [f"{name}: no {k} secret" for k in sorted(wanted) if not secret_ref(env.get(k))]
        problems += [f"{name}: {k} belongs to another role" for k in sorted(present - wanted)]
    return problems


# Releases name an exact version with this many parts (postgres has been major.minor since 10).
VERSION_PARTS = {"postgres": 2}


def image_problems(images: dict[str, str], prefect_version: str) -> list[str]:
    """Every third-party image (a compose `image:` without a build, a Dockerfile's FROM) names an
    exact release; the Prefect server's image is the Prefect the project runs."""
    problems = []
    for where, image in images.items():
        ref = image.split("@", 1)[0]
        name, _, tag = ref.rpartition(":") if ":" in ref else (ref, "", "")
        parts = VERSION_PARTS.get(name, 3)
        if not re.fullmatch(r"\d+" + r"\.\d+" * (parts - 1) + r"(-[\w.-]+)?", tag):
            problems.append(f"{where}: {image} is not pinned to an exact version tag")
        if name == "prefecthq/prefect" and tag.split("-")[0] != prefect_version:
            problems.append(f"{where}: {image} is not prefect {prefect_version}")
    return problems


def auth_config_problems(ini_text: str, initdb_text: str) -> list[str]:
    """MLflow's basic-auth config: no password in the file, a default permission no broader than
    READ, the user store in a database the init scripts create, with no credentials in its URI."""
    import configparser

    from mlflow.server.auth.config import DEFAULT_AUTHORIZATION_FUNCTION
    from mlflow.server.auth.permissions import get_permission

    parser = configparser.ConfigParser()
    parser.read_string(ini_text)
    section = parser["mlflow"]
    problems = []
    if section.get("admin_password"):
        problems.append("admin_password in the auth config (it is a secret file)")
    permission = get_permission(section["default_permission"])  # raises on an unknown name
    if permission.can_update:
        problems.append(f"default_permission {permission.name} lets every user change everything")
    uri = urlsplit(section["database_uri"])
    if uri.username or uri.password:
        problems.append(f"credentials in database_uri {section['database_uri']}")
    created = set(re.findall(r"CREATE DATABASE (\w+)", initdb_text))
    if (uri.hostname, uri.port) != ("postgres", 5432) or uri.path.strip("/") not in created:
        problems.append(f"database_uri {section['database_uri']} is not a database initdb makes")
    if section.get("authorization_function", DEFAULT_AUTHORIZATION_FUNCTION) != (
        DEFAULT_AUTHORIZATION_FUNCTION
    ):
        problems.append("authorization_function is not basic auth")
    return problems


# -- the stack as shipped ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_compose()


@pytest.fixture(scope="module")
def example_env() -> dict[str, str]:
    return read_env_file(ENV_EXAMPLE)


@pytest.fixture(scope="module")
def resolved(compose, example_env) -> dict:
    """The compose mapping with the variables of env.example substituted."""
    return interpolate(compose, example_env)


def test_the_stack_has_its_six_services(compose):
    assert set(compose["services"]) == STACK


def test_every_published_port_binds_to_the_bind_address(compose, resolved):
    assert port_problems(compose["services"]) == []
    published = [
        (name, str(p)) for name, svc in resolved["services"].items() for p in svc.get("ports") or []
    ]
    assert {name for name, _ in published} == {"prefect-server", "mlflow", "dask-scheduler"}
    # With env.example's values every port lands on the loopback interface, each host port once.
    assert all(p.split(":")[0] == "127.0.0.1" for _, p in published)
    host_ports = [p.split(":")[1] for _, p in published]
    assert len(host_ports) == len(set(host_ports))


@pytest.mark.parametrize(
    "ports",
    [
        ["5000:5000"],
        ["0.0.0.0:5000:5000"],
        ["5000"],
        ["${BIND_ADDRESS}:5000:5000"],  # unset -> binds every interface
        ["${BIND_ADDRESS:-127.0.0.1}:5000"],  # host interface with a random host port
        [{"target": 5000, "published": 5000}],
        [{"target": 5000, "published": 5000, "host_ip": "0.0.0.0"}],
    ],
)
def test_the_port_check_rejects_ports_open_to_every_interface(compose, ports):
    services = copy.deepcopy(compose["services"])
    services["mlflow"]["ports"] = ports
    assert len(port_problems(services)) == 1


def test_secrets_reach_containers_only_as_files(compose):
    assert interpolation_problems(COMPOSE.read_text()) == []
    assert secret_problems(compose) == []
    assert command_problems(compose["services"]) == []
    assert wrapper_problems(compose["services"]) == []
    # No container gets the whole .env file, each only the variables its `environment` names.
    for name, svc in compose["services"].items():
        assert "env_file" not in svc, name
    # Postgres reads its password file itself; the other programs' secrets are NAME_FILE too.
    pg = environment(compose["services"]["postgres"])
    assert secret_ref(pg["POSTGRES_PASSWORD_FILE"]) == "postgres_password"
    assert "POSTGRES_PASSWORD" not in pg


@pytest.mark.parametrize(
    "text",
    [
        "${POSTGRES_PASSWORD}",
        "${POSTGRES_PASSWORD:-neucov}",
        "postgresql://${POSTGRES_USER}:${POSTGRES_PASSWORD}@postgres:5432/mlflow",
        "$MLFLOW_TRACKING_PASSWORD",
        "${PREFECT_API_AUTH_STRING}",
    ],
)
def test_the_interpolation_check_rejects_a_secret_variable(text):
    raw = COMPOSE.read_text().replace("MLFLOW_DB: ${MLFLOW_DB:-mlflow}", f"MLFLOW_DB: {text}")
    assert raw != COMPOSE.read_text()
    assert interpolation_problems(raw)


def _edit_postgres_password(c):
    env = c["services"]["postgres"]["environment"]
    del env["POSTGRES_PASSWORD_FILE"]
    env["POSTGRES_PASSWORD"] = "hunter2"


@pytest.mark.parametrize(
    "edit",
    [
        _edit_postgres_password,
        lambda c: c["services"]["prefect-server"]["environment"].update(
            PREFECT_SERVER_API_AUTH_STRING="prefect:pw"
        ),
        lambda c: c["services"]["prefect-server"]["environment"].update(
            PREFECT_API_DATABASE_CONNECTION_URL="postgresql+asyncpg://neucov:pw@postgres/prefect"
        ),
        # a variable naming a secret the service does not mount
        lambda c: c["services"]["dask-worker"]["environment"].update(
            MLFLOW_TRACKING_PASSWORD_FILE="/run/secrets/postgres_password"
        ),
        # a secret mounted where no variable needs it
        lambda c: c["services"]["dask-scheduler"]["secrets"].append("postgres_password"),
        lambda c: c["secrets"].update(postgres_password={"environment": "POSTGRES_PASSWORD"}),
        lambda c: c["secrets"].update(postgres_password={"file": "/home/me/pw"}),
    ],
)
def test_the_secret_check_rejects_secrets_outside_files(compose, edit):
    broken = copy.deepcopy(compose)
    edit(broken)
    assert secret_problems(broken)


@pytest.mark.parametrize(
    "service, args",
    [
        ("mlflow", ["--backend-store-uri=postgresql://neucov:pw@postgres/mlflow"]),
        ("mlflow", ["--password", "x"]),
        ("dask-worker", ["--auth-string=prefect:pw"]),
        ("prefect-worker", ["sh", "-c", "PW=$(cat /run/secrets/x) prefect worker start"]),
    ],
)
def test_the_command_check_rejects_a_secret_in_argv(compose, service, args):
    services = copy.deepcopy(compose["services"])
    services[service]["command"] = [*services[service]["command"], *args]
    assert command_problems(services)


def test_the_wrapper_check_rejects_a_secret_file_nobody_reads(compose):
    services = copy.deepcopy(compose["services"])
    services["mlflow"]["entrypoint"] = ["mlflow", "server"]
    assert wrapper_problems(services)
    services = copy.deepcopy(compose["services"])
    services["prefect-server"]["volumes"] = []
    assert wrapper_problems(services)


def test_every_client_of_mlflow_and_prefect_carries_its_credentials(compose):
    services = compose["services"]
    assert client_problems(services) == []
    clients = {n for n, s in services.items() if "PREFECT_API_URL" in environment(s)}
    assert clients == {"prefect-worker", "dask-worker"}
    # The MLflow server itself needs no tracking client variables, nor Prefect's.
    assert not {"PREFECT_API_URL", "MLFLOW_TRACKING_URI"} & set(environment(services["mlflow"]))


def _without(service: str, key: str):
    return lambda s: s[service]["environment"].pop(key)


@pytest.mark.parametrize(
    "edit",
    [
        _without("dask-worker", "PREFECT_API_AUTH_STRING_FILE"),
        _without("prefect-worker", "MLFLOW_TRACKING_PASSWORD_FILE"),
        _without("prefect-worker", "MLFLOW_TRACKING_USERNAME"),
        _without("prefect-server", "PREFECT_SERVER_API_AUTH_STRING_FILE"),
        lambda s: s["dask-worker"]["environment"].update(
            MLFLOW_TRACKING_PASSWORD_FILE="/run/secrets/mlflow_flask_secret_key"
        ),
        lambda s: s["mlflow"]["command"].remove("--app-name=basic-auth"),
    ],
)
def test_the_client_check_rejects_a_client_without_credentials(compose, edit):
    services = copy.deepcopy(compose["services"])
    edit(services)
    assert client_problems(services)


def hardening_problems(services: dict) -> list[str]:
    """Every service: an explicit non-root user, no capabilities, no privilege gain, a read-only
    root filesystem and a memory limit."""
    problems = []
    for name, svc in services.items():
        user = str(svc.get("user", ""))
        if not user or user.split(":")[0] in ("root", "0"):
            problems.append(f"{name}: user {user!r} (must be set and not root)")
        if svc.get("cap_drop") != ["ALL"]:
            problems.append(f"{name}: cap_drop is {svc.get('cap_drop')}, not [ALL]")
        if svc.get("cap_add"):
            problems.append(f"{name}: cap_add {svc['cap_add']}")
        if "no-new-privileges:true" not in (svc.get("security_opt") or []):
            problems.append(f"{name}: no security_opt no-new-privileges:true")
        if svc.get("read_only") is not True:
            problems.append(f"{name}: root filesystem not read_only")
        limit = svc.get("mem_limit") or (
            ((svc.get("deploy") or {}).get("resources") or {}).get("limits") or {}
        ).get("memory")
        if not limit:
            problems.append(f"{name}: no memory limit")
        if svc.get("privileged") or svc.get("network_mode") == "host":
            problems.append(f"{name}: privileged or on the host network")
    return problems


def separation_problems(services: dict) -> list[str]:
    """Prefect and MLflow reach Postgres as roles of their own (not the superuser, not each
    other's), with passwords of their own; the workers hold no MLflow admin credentials; the
    Dask dashboard is off; MLflow serves the artifacts."""
    problems = []
    pg = environment(services["postgres"])
    prefect, mlflow = environment(services["prefect-server"]), environment(services["mlflow"])
    users = {
        "prefect-server": prefect.get("PREFECT_SERVER_DATABASE_USER"),
        "mlflow": mlflow.get("PGUSER"),
    }
    secrets = {
        "prefect-server": secret_ref(prefect.get("PREFECT_SERVER_DATABASE_PASSWORD_FILE")),
        "mlflow": secret_ref(mlflow.get("PGPASSWORD_FILE")),
    }
    for name in users:
        if not users[name] or users[name] == pg.get("POSTGRES_USER"):
            problems.append(f"{name}: logs in to Postgres as the superuser {users[name]!r}")
        if secrets[name] in (None, secret_ref(pg.get("POSTGRES_PASSWORD_FILE"))):
            problems.append(f"{name}: has the superuser's password file")
        if "postgres_password" in mounted_secrets(services[name]):
            problems.append(f"{name}: mounts the superuser's password")
    if users["prefect-server"] == users["mlflow"] or secrets["prefect-server"] == secrets["mlflow"]:
        problems.append("prefect-server and mlflow share a Postgres role or password")
    for name in ("prefect-worker", "dask-worker"):
        env = environment(services[name])
        if any("ADMIN" in key for key in env) or any("admin" in v for v in env.values()):
            problems.append(f"{name}: MLflow admin settings in its environment")
    scheduler = services["dask-scheduler"]
    if "--no-dashboard" not in program(scheduler) or option(
        program(scheduler), "--dashboard-address"
    ):
        problems.append("dask-scheduler: the dashboard (plain HTTP, no auth) is on")
    if any("8787" in str(p) for s in services.values() for p in s.get("ports") or []):
        problems.append("the Dask dashboard port is published")
    args = program(services["mlflow"])
    if "--serve-artifacts" not in args or not option(args, "--artifacts-destination"):
        problems.append("mlflow: does not serve the artifacts (--serve-artifacts, destination)")
    if option(args, "--default-artifact-root") != "mlflow-artifacts:/":
        problems.append("mlflow: default artifact root is not mlflow-artifacts:/ (served)")
    return problems


def test_every_service_is_hardened(compose):
    services = compose["services"]
    assert hardening_problems(services) == []
    # The image-level user is the Dockerfile's non-root neucov (uid 10001), as compose says.
    assert all(
        s["user"] == "10001:10001" for s in services.values() if s.get("image") == "neucov:cpu"
    )


def _set(service: str, key: str, value):
    return lambda s: s[service].__setitem__(key, value)


@pytest.mark.parametrize(
    "edit",
    [
        lambda s: s["prefect-server"].pop("user"),
        _set("postgres", "user", "0:0"),
        _set("mlflow", "user", "root"),
        _set("dask-worker", "cap_drop", ["NET_RAW"]),
        _set("dask-scheduler", "cap_add", ["SYS_ADMIN"]),
        _set("prefect-worker", "security_opt", []),
        _set("mlflow-users", "read_only", False),
        lambda s: s["postgres"].pop("mem_limit"),
        _set("mlflow", "privileged", True),
    ],
)
def test_the_hardening_check_rejects_a_weaker_service(compose, edit):
    services = copy.deepcopy(compose["services"])
    edit(services)
    assert hardening_problems(services)


def test_services_are_separated_and_mlflow_serves_artifacts(compose, resolved):
    assert separation_problems(compose["services"]) == []
    assert separation_problems(resolved["services"]) == []  # with env.example's values


def _env_set(service: str, key: str, value: str):
    return lambda s: s[service]["environment"].__setitem__(key, value)


@pytest.mark.parametrize(
    "edit",
    [
        _env_set("prefect-server", "PREFECT_SERVER_DATABASE_USER", "${POSTGRES_USER}"),
        _env_set("mlflow", "PGUSER", "${PREFECT_DB_USER:-prefect}"),
        _env_set("mlflow", "PGPASSWORD_FILE", "/run/secrets/postgres_password"),
        _env_set("prefect-worker", "MLFLOW_TRACKING_USERNAME", "${MLFLOW_ADMIN_USER:-admin}"),
        _env_set(
            "dask-worker", "MLFLOW_TRACKING_PASSWORD_FILE", "/run/secrets/mlflow_admin_password"
        ),
        lambda s: s["dask-scheduler"]["command"].remove("--no-dashboard"),
        lambda s: s["dask-scheduler"]["ports"].append("127.0.0.1:8787:8787"),
        lambda s: s["mlflow"]["command"].remove("--serve-artifacts"),
        lambda s: s["mlflow"]["command"].remove("--default-artifact-root=mlflow-artifacts:/"),
    ],
)
def test_the_separation_check_rejects_shared_or_admin_credentials(compose, edit):
    services = copy.deepcopy(compose["services"])
    edit(services)
    assert separation_problems(services)


def test_the_client_check_rejects_a_worker_holding_the_admin_password(compose):
    services = copy.deepcopy(compose["services"])
    services["prefect-worker"]["secrets"].append("mlflow_admin_password")
    assert any("admin password" in p for p in client_problems(services))


def test_dask_speaks_only_tls(compose):
    services = compose["services"]
    assert dask_problems(services) == []
    assert program(services["dask-worker"])[:3] == ["dask", "worker", "tls://dask-scheduler:8786"]


@pytest.mark.parametrize(
    "edit",
    [
        lambda s: s["dask-worker"].update(
            entrypoint=[*WRAPPER, "dask", "worker", "tcp://dask-scheduler:8786"]
        ),
        lambda s: s["dask-scheduler"]["command"].remove("--protocol"),
        _without("dask-worker", "DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION"),
        lambda s: s["dask-scheduler"]["environment"].update(
            DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION="False"
        ),
        _without("dask-worker", f"{TLS}WORKER__KEY"),
        _without("prefect-worker", f"{TLS}CA_FILE"),
        lambda s: s["dask-worker"]["environment"].update(
            {f"{TLS}SCHEDULER__KEY": "/run/secrets/dask_scheduler_key"}
        ),
        lambda s: s["mlflow"].update(environment={f"{TLS}CA_FILE": "/run/secrets/dask_ca"}),
    ],
)
def test_the_dask_check_rejects_plain_tcp_and_missing_certificates(compose, edit):
    services = copy.deepcopy(compose["services"])
    edit(services)
    assert dask_problems(services)


def _third_party_images(compose: dict) -> dict[str, str]:
    images = {
        f"compose {name}": svc["image"]
        for name, svc in compose["services"].items()
        if "build" not in svc
    }
    for path in sorted(DOCKER.glob("Dockerfile.*")):
        for line in path.read_text().splitlines():
            if line.startswith("FROM "):
                images[path.name] = line.split()[1]
    return images


def test_images_are_pinned_to_exact_versions(compose):

    images = _third_party_images(compose)
    assert set(images) == {
        "compose postgres",
        "compose prefect-server",
        "Dockerfile.cpu",
        "Dockerfile.cuda",
    }
    # The Prefect of the lock (what `make setup` installs), not the running one: the floors
    # environment runs an older Prefect on purpose.
    lock = (REPO / "scripts" / "requirements.lock").read_text()
    locked = re.search(r"^prefect==(\S+)$", lock, re.MULTILINE)[1]
    assert image_problems(images, locked) == []


@pytest.mark.parametrize(
    "image",
    [
        "postgres",
        "postgres:latest",
        "postgres:16-bookworm",
        "python:3.11-slim-bookworm",
        "prefecthq/prefect:3-python3.11",
        "prefecthq/prefect:3.9.7-python3.11",  # not the Prefect the project runs
    ],
)
def test_the_image_check_rejects_floating_tags(image):
    assert image_problems({"x": image}, "3.9.8")


def test_mlflow_auth_config_is_sound_and_mounted_where_mlflow_reads_it(compose):
    pytest.importorskip("mlflow.server.auth.permissions")
    ini = (DOCKER / "mlflow-auth.ini").read_text()
    initdb = "".join(p.read_text() for p in sorted((DOCKER / "initdb").glob("*.sh")))
    assert auth_config_problems(ini, initdb) == []
    mlflow = compose["services"]["mlflow"]
    path = environment(mlflow)["MLFLOW_AUTH_CONFIG_PATH"]
    assert f"./mlflow-auth.ini:{path}:ro" in mlflow["volumes"]


@pytest.mark.parametrize(
    "old, new",
    [
        ("default_permission = READ", "default_permission = EDIT"),
        ("default_permission = READ", "default_permission = MANAGE"),
        ("[mlflow]", "[mlflow]\nadmin_password = hunter2"),
        ("postgresql://postgres:5432/", "postgresql://neucov:pw@postgres:5432/"),
        ("/mlflow_auth", "/not_created"),
        ("database_uri = postgresql", "database_uri = sqlite:///basic_auth.db\n# "),
    ],
)
def test_the_auth_config_check_rejects_a_weak_config(old, new):
    pytest.importorskip("mlflow.server.auth.permissions")
    ini = (DOCKER / "mlflow-auth.ini").read_text()
    assert old in ini
    initdb = "".join(p.read_text() for p in sorted((DOCKER / "initdb").glob("*.sh")))
    assert auth_config_problems(ini.replace(old, new), initdb)


def test_mlflow_server_accepts_the_host_names_it_is_reached_by(resolved):
    mlflow_cli = pytest.importorskip("mlflow.cli")
    from mlflow.server.security_utils import is_allowed_host_header

    svc = resolved["services"]["mlflow"]
    args = program(svc)
    assert args[:2] == ["mlflow", "server"]
    # MLflow's own option parser takes the command as written (an unknown option would raise).
    params = mlflow_cli.cli.commands["server"].make_context("server", args[2:]).params
    assert params["app_name"] == "basic-auth"
    hosts = [h.strip() for h in params["allowed_hosts"].split(",")]
    assert "*" not in hosts
    # Host headers the server receives: the compose host name (with its port, as every client
    # in the stack sends it), and the published port on the host.
    headers = {"mlflow", f"mlflow:{params['port']}"}
    for other in resolved["services"].values():
        uri = environment(other).get("MLFLOW_TRACKING_URI")
        if uri:
            headers.add(urlsplit(uri).netloc)
    for port in svc["ports"]:
        ip, host_port, _ = str(port).split(":")
        headers |= {f"{ip}:{host_port}", f"localhost:{host_port}"}
    assert {h: is_allowed_host_header(hosts, h) for h in sorted(headers)} == dict.fromkeys(
        sorted(headers), True
    )
    assert not is_allowed_host_header(hosts, "evil.example:5000")


def test_service_urls_name_services_of_the_stack_on_their_ports(resolved):
    services = resolved["services"]
    prefect_port = option(program(services["prefect-server"]), "--port")
    mlflow_port = option(program(services["mlflow"]), "--port")
    dask_port = option(program(services["dask-scheduler"]), "--port")
    for name in ("prefect-worker", "dask-worker"):
        env = environment(services[name])
        api = urlsplit(env["PREFECT_API_URL"])
        assert (api.hostname, str(api.port), api.path) == ("prefect-server", prefect_port, "/api")
        track = urlsplit(env["MLFLOW_TRACKING_URI"])
        assert (track.hostname, str(track.port)) == ("mlflow", mlflow_port)
    scheduler = urlsplit(program(services["dask-worker"])[2])
    assert (scheduler.scheme, scheduler.hostname, str(scheduler.port)) == (
        "tls",
        "dask-scheduler",
        dask_port,
    )
    prefect_db = environment(services["prefect-server"])
    assert prefect_db["PREFECT_SERVER_DATABASE_HOST"] == "postgres"
    assert prefect_db["PREFECT_SERVER_DATABASE_PORT"] == "5432"
    backend = urlsplit(environment(services["mlflow"])["MLFLOW_BACKEND_STORE_URI"])
    assert (backend.hostname, backend.port, backend.username) == ("postgres", 5432, None)
    for name, svc in services.items():
        deps = svc.get("depends_on") or []
        assert set(deps) <= set(services), name


def _copy_sources(dockerfile: Path) -> list[str]:
    sources = []
    for line in dockerfile.read_text().splitlines():
        if line.startswith("COPY ") and "--from" not in line:
            sources += line.split()[1:-1]
    return sources


def test_builds_refer_to_files_that_exist(compose):
    builds = 0
    for name, svc in compose["services"].items():
        image = svc.get("image", "")
        if "build" not in svc:
            assert not image.startswith("neucov"), f"{name}: image {image} has no build"
            continue
        builds += 1
        context = (DOCKER / svc["build"]["context"]).resolve()
        dockerfile = context / svc["build"].get("dockerfile", "Dockerfile")
        assert dockerfile.is_file(), f"{name}: {dockerfile}"
        for src in _copy_sources(dockerfile):
            assert (context / src).exists(), f"{dockerfile.name}: COPY {src} not in {context}"
        for volume in svc.get("volumes") or []:
            host = str(volume).split(":")[0]
            if host.startswith("."):
                assert (DOCKER / host).exists(), f"{name}: volume {volume}"
    assert builds == 5  # the worker, MLflow, its user maker and Dask run the project image
    for name in ("Dockerfile.cpu", "Dockerfile.cuda"):
        for src in _copy_sources(DOCKER / name):
            assert (REPO / src).exists(), f"{name}: COPY {src}"
    assert sorted(p.name for p in (DOCKER / "initdb").glob("*.sh"))


@pytest.mark.parametrize("name", ["Dockerfile.cpu", "Dockerfile.cuda"])
def test_dockerfile_installs_libusb_and_pins_torch(name):
    import tomllib

    from packaging.requirements import Requirement
    from packaging.version import Version

    text = (DOCKER / name).read_text().replace("\\\n", " ")
    runs = [line for line in text.splitlines() if line.startswith("RUN ")]
    assert any("apt-get install" in r and re.search(r"\blibusb-1\.0-0\b", r) for r in runs)
    pins = re.findall(r"pip install[^\n]*?\btorch==(\d+\.\d+\.\d+)", text)
    assert len(pins) == 1, pins
    # The pin satisfies the project's own torch requirement, and the images agree.
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    (torch_req,) = [Requirement(d) for d in deps if Requirement(d).name == "torch"]
    assert Version(pins[0]) in torch_req.specifier
    other = "Dockerfile.cuda" if name == "Dockerfile.cpu" else "Dockerfile.cpu"
    assert re.findall(r"torch==(\d+\.\d+\.\d+)", (DOCKER / other).read_text()) == pins
    # Extras the image installs exist in pyproject.toml.
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    for extra in re.findall(r'pip install "\.\[([a-z,]+)\]"', text):
        assert set(extra.split(",")) <= set(extras)


# Libraries every Linux image has (glibc and the compiler runtime): not apt-get's business here.
TOOLCHAIN = re.compile(r"^(libc|libm|libdl|librt|libpthread|libstdc\+\+|libgcc_s)\.so|^ld-linux")


def _open3d_system_packages() -> dict[str, str]:
    """soname -> Debian package of the system libraries that Open3D's native modules link
    directly (read from the installed wheel's ELF headers and this machine's dpkg database)."""
    import importlib.util

    spec = importlib.util.find_spec("open3d")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("open3d is not installed")
    if not (shutil.which("readelf") and shutil.which("dpkg")):
        pytest.skip("needs readelf and dpkg (a Debian-family machine)")
    root = Path(spec.submodule_search_locations[0])
    shipped = {p.name for p in root.iterdir()}
    needed: set[str] = set()
    for elf in [*root.glob("libOpen3D.so*"), *root.glob("pybind*.so")]:
        out = subprocess.run(["readelf", "-d", str(elf)], capture_output=True, text=True).stdout
        needed |= set(re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", out))
    packages = {}
    for soname in sorted(needed - shipped):
        if TOOLCHAIN.search(soname):
            continue
        owner = subprocess.run(["dpkg", "-S", f"*/{soname}"], capture_output=True, text=True)
        if owner.returncode != 0:
            pytest.skip(f"{soname} is not from a Debian package on this machine")
        packages[soname] = owner.stdout.split(":")[0].strip()
    return packages


def _apt_packages(dockerfile: Path) -> set[str]:
    text = dockerfile.read_text().replace("\\\n", " ")
    found: set[str] = set()
    for cmd in re.findall(r"apt-get install ([^&;\n]+)", text):
        found |= {w for w in cmd.split() if not w.startswith("-")}
    return found


@pytest.mark.parametrize("name", ["Dockerfile.cpu", "Dockerfile.cuda"])
def test_dockerfile_installs_every_system_library_open3d_links(name):
    """`import open3d` loads libOpen3D, which links libusb, libudev, libGL, libEGL and libX11;
    slim and CUDA base images ship none of the GL/X11 ones."""
    packages = _open3d_system_packages()
    assert "libusb-1.0.so.0" in packages  # the one DESIGN.md measured
    missing = {so: pkg for so, pkg in packages.items() if pkg not in _apt_packages(DOCKER / name)}
    assert missing == {}, f"{name} does not apt-get install {sorted(set(missing.values()))}"


def test_env_file_is_ignored_and_the_example_lists_every_variable(compose, example_env):
    lines = {line.strip() for line in (REPO / ".gitignore").read_text().splitlines()}
    assert lines & {"docker/.env", ".env", "/docker/.env", "*.env"}
    _assert_git_ignores("docker/.env")
    used = variables(COMPOSE.read_text())
    assert set(used) <= set(example_env), sorted(set(used) - set(example_env))
    assert not [key for key in example_env if SECRET_NAME.search(key)]  # settings only
    # The init scripts run inside postgres: what they read must reach that container.
    pg = compose["services"]["postgres"]
    provided = set(environment(pg)) | (
        set(example_env) if ".env" in pg.get("env_file", []) else set()
    )
    for script in (DOCKER / "initdb").glob("*.sh"):
        assert set(variables(script.read_text())) <= provided, script.name


def _assert_git_ignores(path: str) -> None:
    if not (shutil.which("git") and (REPO / ".git").exists()):
        return
    ignored = subprocess.run(["git", "check-ignore", "-q", path], cwd=REPO, capture_output=True)
    assert ignored.returncode == 0, f"git does not ignore {path}"
    tracked = subprocess.run(
        ["git", "ls-files", path], cwd=REPO, capture_output=True, text=True
    ).stdout
    assert tracked.strip() == "", f"{path} is in git"


def make_secret_files(docker_dir: Path) -> None:
    """Run docker/make-secrets.sh and docker/make-certs.sh as a user would, into `docker_dir`
    (a copy of docker/)."""
    if not shutil.which("openssl"):
        pytest.skip("make-certs.sh needs openssl")
    env = {**os.environ, "PYTHON": sys.executable}
    for script in ("make-secrets.sh", "make-certs.sh"):
        run = subprocess.run(
            ["sh", str(docker_dir / script)], env=env, capture_output=True, text=True, timeout=60
        )
        assert run.returncode == 0, f"{script}: {run.stderr}"


def copy_docker_dir(tmp_path: Path) -> Path:
    """docker/ without its secrets, certificates and .env (never in git)."""
    work = tmp_path / "docker"
    ignore = shutil.ignore_patterns(".env", "secrets", "certs")
    shutil.copytree(DOCKER, work, ignore=ignore)
    return work


def test_the_scripts_make_every_secret_file_and_git_ignores_them(compose, tmp_path):
    work = copy_docker_dir(tmp_path)
    make_secret_files(work)
    files = {name: work / spec["file"] for name, spec in compose["secrets"].items()}
    assert {n: p.is_file() and p.stat().st_size > 0 for n, p in files.items()} == dict.fromkeys(
        files, True
    )
    # Random, distinct, and kept on a second run (Postgres and MLflow keep their first password).
    values = {n: p.read_text() for n, p in files.items()}
    assert len(set(values.values())) == len(values)
    make_secret_files(work)
    assert {n: p.read_text() for n, p in files.items() if "secrets/" in str(p)} == {
        n: v for n, v in values.items() if "secrets/" in str(files[n])
    }
    # Other users of the machine cannot list the folders; the containers' users read the files.
    for folder in {p.parent for p in files.values()}:
        assert folder.stat().st_mode & 0o077 == 0, folder
    for name in {"secrets", "certs"}:
        _assert_git_ignores(f"docker/{name}/any-file")
    dockerignore = set((REPO / ".dockerignore").read_text().split())
    assert {"docker/secrets", "docker/certs"} <= dockerignore  # outside the build context


def _compose_plugin() -> bool:
    if not shutil.which("docker"):
        return False
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
    return probe.returncode == 0


def test_docker_compose_config_accepts_the_file(tmp_path):
    if not _compose_plugin():
        pytest.skip("no docker CLI with the compose plugin (`docker compose version` failed)")
    # A copy of docker/ with .env made from env.example and the secret files made by the scripts
    # (the real ones are never in git); the build context `..` is the copy's parent, which
    # `config` does not read.
    work = copy_docker_dir(tmp_path)
    make_secret_files(work)
    shutil.copy(ENV_EXAMPLE, work / ".env")
    used = variables(COMPOSE.read_text())
    env = {k: v for k, v in os.environ.items() if k not in used}  # env.example decides
    result = subprocess.run(
        ["docker", "compose", "-f", str(work / "compose.yaml"), "config", "--format", "json"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    config = json.loads(result.stdout)
    assert set(config["services"]) == STACK
    for name, svc in config["services"].items():
        for port in svc.get("ports") or []:
            assert port.get("host_ip") == "127.0.0.1", (name, port)
