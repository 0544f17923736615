"""`neucov config show` prints the resolved profile and its hashes; `neucov doctor` has a line
per check and fails (exit 1) on a dead Prefect API or tracking server."""

from pathlib import Path

import yaml
from service_utils import free_port
from typer.testing import CliRunner

from neucov.config import parse_overrides
from neucov.flows.cli import app

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _cli(tmp_path, *args):
    return runner.invoke(
        app, ["--catalog", str(REPO / "data_catalog.yaml"), "--data-root", str(tmp_path), *args]
    )


def test_config_show_is_the_resolved_profile_with_its_hash(tmp_path, catalog_for, sim_root):
    result = _cli(
        tmp_path, "config", "show", "--profile", "test", "--set", "perturbation.n_trials=9"
    )
    assert result.exit_code == 0, result.output
    shown = yaml.safe_load(result.stdout)
    cfg = catalog_for(sim_root).config("test", parse_overrides(["perturbation.n_trials=9"]))
    assert shown == cfg.model_dump(mode="json") and shown["perturbation"]["n_trials"] == 9
    assert f"result hash (the covariance rows' config_hash): {cfg.result_hash()}" in result.stdout


def test_doctor_has_a_line_per_check_and_passes_here(tmp_path, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    result = _cli(tmp_path, "doctor")
    assert result.exit_code == 0, result.output
    names = [line.split()[1].rstrip(":") for line in result.stdout.splitlines()]
    assert names[:5] == ["libusb", "open3d", "kernel", "prefect", "tracking"], names
    assert "data" in names  # one per sequence dataset of the catalog


def test_doctor_fails_on_a_dead_prefect_api_and_tracking_server(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", f"http://127.0.0.1:{free_port()}/api")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{free_port()}")
    result = _cli(tmp_path, "doctor")
    assert result.exit_code == 1, result.output
    failed = [line for line in result.stdout.splitlines() if line.startswith("fail")]
    assert [line.split()[1] for line in failed] == ["prefect:", "tracking:"], result.stdout
    assert "does not answer" in failed[0] and "does not answer" in failed[1]
