"""The Docker stack in docker/, checked without a Docker daemon: services, published ports,
credentials, the MLflow host allow-list (with MLflow's own parser and matcher), service URLs,
builds and Dockerfiles, the env file; plus `docker compose config` where the compose plugin is
installed.

The checks are functions of a compose mapping, so each one is also shown to reject a broken
variant of the file (a check that cannot fail proves nothing).
"""

from __future__ import annotations

import copy
import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
COMPOSE = DOCKER / "compose.yaml"
ENV_EXAMPLE = DOCKER / "env.example"
STACK = {"postgres", "prefect-server", "prefect-worker", "mlflow", "dask-scheduler", "dask-worker"}
BIND = "${BIND_ADDRESS:-127.0.0.1}"
SECRET_NAME = re.compile(r"(PASSWORD|SECRET|TOKEN|API_KEY|ACCESS_KEY)", re.IGNORECASE)
# ${NAME}, ${NAME:-default}, ${NAME-default}, ${NAME:?error}, ${NAME:+alt}, or bare $NAME.
VAR = re.compile(
    r"\$(?:\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<op>:?[-?+])?(?P<arg>[^}]*)\}"
    r"|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))"
)
ONLY_REFS = re.compile(r"^(?:\$\{[A-Za-z_][A-Za-z0-9_]*\})+$")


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


def option(args: list[str], name: str) -> str | None:
    for i, arg in enumerate(args):
        if arg.startswith(f"{name}="):
            return arg.split("=", 1)[1]
        if arg == name and i + 1 < len(args):
            return args[i + 1]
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


def secret_problems(raw_text: str, services: dict) -> list[str]:
    """Credentials only as ${VAR} references: no literal secret values, no secret defaults, no
    literal user:password in a URL."""
    problems = [
        f"${{{var}}} has an inline default (a password in the file)"
        for var, default in variables(raw_text).items()
        if SECRET_NAME.search(var) and default is not None
    ]
    for name, svc in services.items():
        for key, value in environment(svc).items():
            if SECRET_NAME.search(key) and not ONLY_REFS.match(value):
                problems.append(f"{name}: {key} is not a ${{VAR}} reference")
        for text in [*environment(svc).values(), *command(svc)]:
            for user, password in re.findall(r"://([^:/@\s]+):([^@/\s]+)@", text):
                for part in (user, password):
                    if not ONLY_REFS.match(part):
                        problems.append(f"{name}: literal credential {part!r} in {text!r}")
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


def test_credentials_come_only_from_variables(compose, example_env):
    raw = COMPOSE.read_text()
    assert secret_problems(raw, compose["services"]) == []
    # The variables holding them are the env file's; no container gets the whole file, each
    # only the variables its own `environment` names.
    for name, svc in compose["services"].items():
        assert "env_file" not in svc, name
    assert {"POSTGRES_USER", "POSTGRES_PASSWORD"} <= set(example_env)
    # The MLflow backend URI (with the password) is not on a command line.
    assert not [a for a in command(compose["services"]["mlflow"]) if "backend-store" in a]
    assert (
        "POSTGRES_PASSWORD"
        in environment(compose["services"]["mlflow"])["MLFLOW_BACKEND_STORE_URI"]
    )


@pytest.mark.parametrize(
    "edit",
    [
        lambda s: s["postgres"]["environment"].update(POSTGRES_PASSWORD="hunter2"),
        lambda s: s["postgres"]["environment"].update(POSTGRES_PASSWORD="x${POSTGRES_PASSWORD}"),
        lambda s: s["mlflow"]["command"].append("--backend-store-uri=postgresql://neucov:pw@db/m"),
        lambda s: s["prefect-server"]["environment"].update(
            PREFECT_API_DATABASE_CONNECTION_URL="postgresql+asyncpg://${POSTGRES_USER}:pw@db/p"
        ),
    ],
)
def test_the_credential_check_rejects_literal_secrets(compose, edit):
    services = copy.deepcopy(compose["services"])
    edit(services)
    assert secret_problems(COMPOSE.read_text(), services)


def test_the_credential_check_rejects_a_default_password(compose):
    raw = COMPOSE.read_text().replace("${POSTGRES_PASSWORD}", "${POSTGRES_PASSWORD:-neucov}")
    assert secret_problems(raw, compose["services"])


def test_mlflow_server_accepts_the_host_names_it_is_reached_by(resolved):
    mlflow_cli = pytest.importorskip("mlflow.cli")
    from mlflow.server.security_utils import is_allowed_host_header

    svc = resolved["services"]["mlflow"]
    args = command(svc)
    assert args[:2] == ["mlflow", "server"]
    # MLflow's own option parser takes the command as written (an unknown option would raise).
    params = mlflow_cli.cli.commands["server"].make_context("server", args[2:]).params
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
    prefect_port = option(command(services["prefect-server"]), "--port")
    mlflow_port = option(command(services["mlflow"]), "--port")
    dask_port = option(command(services["dask-scheduler"]), "--port")
    for name in ("prefect-worker", "mlflow", "dask-scheduler", "dask-worker"):
        env = environment(services[name])
        api = urlsplit(env["PREFECT_API_URL"])
        assert (api.hostname, str(api.port), api.path) == ("prefect-server", prefect_port, "/api")
        track = urlsplit(env["MLFLOW_TRACKING_URI"])
        assert (track.hostname, str(track.port)) == ("mlflow", mlflow_port)
    scheduler = urlsplit(command(services["dask-worker"])[2])
    assert (scheduler.scheme, scheduler.hostname, str(scheduler.port)) == (
        "tcp",
        "dask-scheduler",
        dask_port,
    )
    for url in (
        services["prefect-server"]["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"],
        environment(services["mlflow"])["MLFLOW_BACKEND_STORE_URI"],
    ):
        assert (urlsplit(url).hostname, urlsplit(url).port) == ("postgres", 5432)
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
    assert builds == 4  # the worker, MLflow and Dask run the project image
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
    if shutil.which("git") and (REPO / ".git").exists():
        ignored = subprocess.run(
            ["git", "check-ignore", "-q", "docker/.env"], cwd=REPO, capture_output=True
        )
        assert ignored.returncode == 0
        tracked = subprocess.run(
            ["git", "ls-files", "docker/.env"], cwd=REPO, capture_output=True, text=True
        )
        assert tracked.stdout.strip() == ""
    used = variables(COMPOSE.read_text())
    assert set(used) <= set(example_env), sorted(set(used) - set(example_env))
    # The init scripts run inside postgres: what they read must reach that container.
    pg = compose["services"]["postgres"]
    provided = set(environment(pg)) | (
        set(example_env) if ".env" in pg.get("env_file", []) else set()
    )
    for script in (DOCKER / "initdb").glob("*.sh"):
        assert set(variables(script.read_text())) <= provided, script.name


def _compose_plugin() -> bool:
    if not shutil.which("docker"):
        return False
    probe = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
    return probe.returncode == 0


def test_docker_compose_config_accepts_the_file(tmp_path):
    if not _compose_plugin():
        pytest.skip("no docker CLI with the compose plugin (`docker compose version` failed)")
    # A copy of docker/ with .env made from env.example (the real .env is never in git); the
    # build context `..` is the copy's parent, which `config` does not read.
    work = tmp_path / "docker"
    shutil.copytree(DOCKER, work, ignore=shutil.ignore_patterns(".env"))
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
