"""The images run as a non-root user, the build context leaves out secrets and environments, and
the Dockerfiles copy every file pyproject.toml needs to build (its license file included)."""

import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCKERFILES = sorted((REPO / "docker").glob("Dockerfile.*"))


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_image_runs_as_a_non_root_user(path):
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    users = [i for i, words in enumerate(lines) if words[0] == "USER"]
    assert users, f"{path.name}: no USER line (the container would run as root)"
    last = users[-1]
    assert lines[last][1] not in ("root", "0")
    # Nothing after the switch needs root again.
    assert not [w for w in lines[last:] if w[0] == "RUN" and "apt-get" in w]


@pytest.mark.parametrize("path", DOCKERFILES, ids=lambda p: p.name)
def test_dockerfile_copies_what_the_build_needs(path):
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    needed = {"pyproject.toml", project["readme"], *project.get("license-files", [])}
    copied = set()
    for line in path.read_text().splitlines():
        if line.startswith("COPY "):
            copied.update(line.split()[1:-1])
    assert needed <= copied, needed - copied


def test_build_context_leaves_out_secrets_and_environments():
    ignored = {
        line.strip()
        for line in (REPO / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    }
    assert {".git", ".venv*", "data", "docker/.env", "**/.env"} <= ignored
