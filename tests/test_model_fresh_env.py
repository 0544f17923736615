"""The logged covariance model loads and predicts in a fresh virtual environment built from its
own requirements.txt alone (models-from-code: the neucov code it needs travels with it), and
predicts there what it predicts here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


@pytest.mark.slow
def test_logged_model_predicts_in_a_fresh_environment(tmp_path, monkeypatch):
    import mlflow
    import torch

    from neucov.config import ModelConfig
    from neucov.flows import tracking
    from neucov.learning.data import ScanPreparer
    from neucov.learning.model import build_model

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    mlflow.set_tracking_uri(uri)
    exp = mlflow.create_experiment("e", artifact_location=(tmp_path / "art").as_uri())
    torch.manual_seed(0)
    model = build_model(ModelConfig(size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8))
    with mlflow.start_run(experiment_id=exp):
        logged = tracking.log_covariance_model(model, ScanPreparer(0.8), "m")
    folder = Path(
        mlflow.artifacts.download_artifacts(logged.model_uri, dst_path=str(tmp_path / "m"))
    )
    mlflow.set_tracking_uri(None)
    requirements = (folder / "requirements.txt").read_text()
    assert "torch==" in requirements and "mlflow==" in requirements, requirements
    example = folder / "input_example.json"
    assert example.is_file() and (folder / "mlflow_model_code.py").is_file()
    here = np.asarray(
        mlflow.pyfunc.load_model(str(folder)).predict(tracking.input_example(ScanPreparer(0.8)))
    )

    venv = tmp_path / "fresh"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = str(venv / "bin" / "python")
    install = subprocess.run(
        [py, "-m", "pip", "install", "-q", "-r", str(folder / "requirements.txt")],
        capture_output=True,
        text=True,
        timeout=1500,
        check=False,
    )
    assert install.returncode == 0, install.stderr[-3000:]
    code = (
        "import json, sys, numpy as np, mlflow\n"
        "m = mlflow.pyfunc.load_model(sys.argv[1])\n"
        "x = m.metadata.load_input_example(sys.argv[1])\n"
        "import neucov; assert neucov.__file__.startswith(sys.argv[1]), neucov.__file__\n"
        "print(json.dumps(np.asarray(m.predict(x)).tolist()))\n"
    )
    run = subprocess.run(
        [py, "-c", code, str(folder)],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    there = np.asarray(json.loads(run.stdout.strip().splitlines()[-1]))
    assert there.shape == (2, 36)
    np.testing.assert_allclose(there, here, rtol=1e-6, atol=1e-12)
