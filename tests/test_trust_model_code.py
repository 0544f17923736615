"""A crafted MLflow model folder runs no code in any neucov path that loads a model.

Two folders whose loading runs code: a pyfunc whose pickled python_model writes a marker file
when it is unpickled, and a models-from-code folder whose code writes it when it is imported.
Every loading path (the library loader, `train --init-from`, `evaluate-model --model-uri`,
`evaluate-kalman --model-uri`, `predict --model-uri`) must refuse them with one line naming
the file, the marker absent; `--trust-model-code` (or a registry the catalog trusts) runs them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from neucov.flows import tracking
from neucov.flows.cli import app
from neucov.learning.model_files import UntrustedModelError

runner = CliRunner()


def _pickled_folder(folder: Path, marker: Path) -> str:
    """A pyfunc folder whose python_model.pkl writes ``marker`` when unpickled."""
    import mlflow

    class Payload(mlflow.pyfunc.PythonModel):  # local: cloudpickle stores it by value
        def __setstate__(self, state):
            Path(state["marker"]).write_text("unpickled")
            self.__dict__.update(state)

        def predict(self, context, model_input, params=None):
            return np.zeros((len(model_input), 36))

    payload = Payload()
    payload.marker = str(marker)
    mlflow.pyfunc.save_model(str(folder), python_model=payload)
    return "python_model.pkl"


def _code_folder(folder: Path, marker: Path, tmp_path: Path) -> str:
    """A models-from-code folder whose code writes ``marker`` when MLflow runs it."""
    import mlflow

    code = tmp_path / "crafted_model.py"
    code.write_text(
        "from pathlib import Path\n"
        "import numpy as np\n"
        "import mlflow\n"
        f"Path({str(marker)!r}).write_text('imported')\n"
        "class M(mlflow.pyfunc.PythonModel):\n"
        "    def predict(self, context, model_input, params=None):\n"
        "        return np.zeros((len(model_input), 36))\n"
        "mlflow.models.set_model(M())\n"
    )
    mlflow.pyfunc.save_model(str(folder), python_model=str(code))
    code.unlink()  # loading must use the folder's own copy
    return "crafted_model.py"


@pytest.fixture(params=["pickle", "code"])
def crafted(request, tmp_path):
    """(folder, the file that would run, marker path), the marker absent."""
    folder, marker = tmp_path / "crafted", tmp_path / "marker.txt"
    if request.param == "pickle":
        name = _pickled_folder(folder, marker)
    else:
        name = _code_folder(folder, marker, tmp_path)
    marker.unlink(missing_ok=True)  # saving may have run it once
    assert (folder / "MLmodel").is_file()
    return folder, name, marker


def test_the_library_loaders_refuse_and_run_nothing(crafted):
    folder, name, marker = crafted
    for load in (
        lambda: tracking.load_scan_model(str(folder)),
        lambda: tracking.load_scan_model(folder.as_uri()),
        lambda: tracking.init_state(folder.as_uri()),
        lambda: tracking.init_state(str(folder)),
    ):
        with pytest.raises(UntrustedModelError) as info:
            load()
        message = str(info.value)
        assert folder.name in message and name in message and "\n" not in message
        assert "--trust-model-code" in message
        assert not marker.exists()


def test_trust_runs_the_folder_code_by_flag_or_by_trusted_registry(crafted, tmp_path):
    from neucov.flows.catalog import Catalog

    folder, _, marker = crafted
    model = tracking.load_scan_model(str(folder), trust_model_code=True)
    assert marker.exists()
    assert model.predict([(np.zeros((10, 3)), None)]).shape == (1, 6, 6)
    marker.unlink()
    # A catalog that trusts the folder's location loads it as trusted, one that does not refuses.
    text = (Path(__file__).resolve().parents[1] / "data_catalog.yaml").read_text()
    trusting = text.replace("trusted_registries: []", f"trusted_registries: [{tmp_path.as_uri()}]")
    assert trusting != text
    (tmp_path / "trusting.yaml").write_text(trusting)
    (tmp_path / "plain.yaml").write_text(text)
    plain = Catalog.load(tmp_path / "plain.yaml", tmp_path / "data")
    with pytest.raises(UntrustedModelError):
        tracking.load_scan_model(folder.as_uri(), plain)
    assert not marker.exists()
    tracking.load_scan_model(folder.as_uri(), Catalog.load(tmp_path / "trusting.yaml"))
    assert marker.exists()


def test_a_pickled_weights_file_in_a_neucov_folder_is_refused(tmp_path):
    """A folder that looks like neucov's (model.json) but whose weights.pt asks to call a
    Python global: torch.load(weights_only=True) refuses it."""
    import pickle

    from neucov.config import ModelConfig
    from neucov.errors import DataError
    from neucov.learning.data import ScanPreparer
    from neucov.learning.model import build_model
    from neucov.learning.model_files import load_model_folder, write_model_files

    marker = tmp_path / "marker.txt"
    model = build_model(ModelConfig(size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8))
    write_model_files(model, ScanPreparer(0.8), tmp_path / "m")

    class Boom:
        def __reduce__(self):
            return (exec, (f"open({str(marker)!r}, 'w').write('ran')",))

    (tmp_path / "m" / "weights.pt").write_bytes(pickle.dumps({"x": Boom()}))
    with pytest.raises(DataError, match="weights.pt"):
        load_model_folder(tmp_path / "m")
    assert not marker.exists()


def test_predict_refuses_a_crafted_model_and_runs_it_with_the_flag(crafted, sim_root, tmp_path):
    folder, name, marker = crafted
    scan = tmp_path / "scan.npy"
    reader_scan = sorted((sim_root / "sequences" / "00" / "velodyne").glob("*.bin"))[5]
    np.save(scan, np.fromfile(reader_scan, dtype="<f4").reshape(-1, 4))
    cloud = tmp_path / "map.npy"
    np.save(cloud, np.fromfile(reader_scan, dtype="<f4").reshape(-1, 4)[:, :3])
    args = ["predict", str(scan), "--map", str(cloud), "--model-uri", str(folder),
            "--profile", "test"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    assert name in result.output and "Traceback" not in result.output
    assert not marker.exists()
    trusted = runner.invoke(app, [*args, "--trust-model-code"])
    assert marker.exists(), trusted.output


#: Runs the `neucov` app on each argument list in turn, in one process (the imports once), and
#: after each reports its exit code and whether the marker exists, on stderr.
DRIVER = """
import json, sys
from pathlib import Path
import click
from neucov.flows.cli import app
marker = Path(sys.argv[1])
for label, args in json.loads(sys.argv[2]).items():
    try:
        rc = app(args, standalone_mode=False)  # click returns an Exit's code here
        rc = rc if isinstance(rc, int) else 0
    except click.exceptions.Exit as exc:
        rc = exc.exit_code
    except SystemExit as exc:
        rc = exc.code
    print(f"@@ {label} rc={rc} marker={marker.exists()}", file=sys.stderr, flush=True)
"""


@pytest.mark.slow
def test_every_flow_command_refuses_a_crafted_model(
    crafted, prefect_harness, catalog_for, sim_root, tmp_path
):
    """train --init-from, evaluate-model --model-uri and evaluate-kalman --model-uri, each the real
    command (in a process of their own): exit 2, one line naming the file and no traceback,
    nothing run; with --trust-model-code the code runs. The flows refuse on their own too."""
    import json
    import os
    import subprocess
    import sys

    folder, name, marker = crafted
    catalog = catalog_for(sim_root, tmp_path / "data")
    env = {**os.environ, "PREFECT_API_URL": prefect_harness}
    env.pop("MLFLOW_TRACKING_URI", None)
    common = ["--catalog", str(catalog.file), "--data-root", str(tmp_path / "data")]
    kalman = ["evaluate-kalman", "--profile", "test", "--strategies", "predicted",
              "--model-uri", str(folder)]  # fmt: skip
    commands = {
        "train": ["train", "--profile", "test", "--init-from", folder.as_uri()],
        "train-path": ["train", "--profile", "test", "--init-from", str(folder)],
        "evaluate-model": ["evaluate-model", "--profile", "test", "--model-uri", f"x={folder}"],
        "evaluate-kalman": kalman,
        "trusted": [*kalman, "--trust-model-code"],
    }
    commands = {label: [*common, *args] for label, args in commands.items()}
    run = subprocess.run(
        [sys.executable, "-c", DRIVER, str(marker), json.dumps(commands)],
        capture_output=True, text=True, timeout=900, env=env, cwd=tmp_path,
    )  # fmt: skip
    blocks, errors = {}, []
    for line in run.stderr.splitlines():
        if line.startswith(("error:", "Traceback")):
            errors.append(line)
        elif line.startswith("@@ "):
            label, rc, seen = line[3:].split()
            blocks[label] = (rc, seen, errors)
            errors = []
    assert set(blocks) == set(commands), run.stderr[-4000:]
    for label in ("train", "train-path", "evaluate-model", "evaluate-kalman"):
        rc, seen, lines = blocks[label]
        assert rc == "rc=2" and seen == "marker=False", (label, blocks[label])
        assert len(lines) == 1 and name in lines[0] and "--trust-model-code" in lines[0], label
    assert blocks["trusted"][1] == "marker=True", blocks["trusted"]
    marker.unlink()

    # The flows themselves refuse too (a deployment calls them without the command line).
    from neucov.flows.evaluate import evaluate_kalman
    from neucov.flows.spec import RunSpec
    from neucov.flows.train import evaluate_covariance_model, train_covariance_model

    os.environ["PREFECT_API_URL"] = prefect_harness
    try:
        spec = RunSpec(catalog_file=str(catalog.file), data_root=str(tmp_path / "data"),
                       profile="test")  # fmt: skip
        init = spec.model_copy(update={"overrides": {"train": {"init_from": folder.as_uri()}}})
        for call in (
            lambda: evaluate_kalman(spec=spec, model_uri=str(folder), strategies=["predicted"]),
            lambda: evaluate_covariance_model(spec=spec, model_uris={"x": str(folder)}),
            lambda: train_covariance_model(spec=init),
        ):
            with pytest.raises(UntrustedModelError, match=name):
                call()
            assert not marker.exists()
    finally:
        os.environ.pop("PREFECT_API_URL", None)


def test_a_folder_with_a_self_describing_weights_file_loads_without_its_code(sim_root, tmp_path):
    """A model folder whose neucov file is a weights.pt holding its own spec (no model.json),
    beside a models-from-code file that would write the marker: the network loads from the
    weights alone and predicts what the network in memory predicts; the code never runs."""
    import yaml

    from neucov.config import ModelConfig
    from neucov.datasets import open_sequence
    from neucov.learning.checkpoint import save_weights
    from neucov.learning.data import ScanPreparer
    from neucov.learning.inference import predict_covariances
    from neucov.learning.model import build_model

    marker = tmp_path / "marker.txt"
    folder = tmp_path / "legacy"
    (folder / "artifacts").mkdir(parents=True)
    model = build_model(ModelConfig(size="tiny", covariance_from="bottleneck", scan_voxel_m=0.8))
    save_weights(model, ScanPreparer(0.8), folder / "artifacts" / "weights.pt")
    (folder / "mlflow_model_code.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    pyfunc = {
        "loader_module": "mlflow.pyfunc.loaders.code_model",
        "model_code_path": str(folder / "mlflow_model_code.py"),
        "artifacts": {"weights": {"path": "artifacts/weights.pt"}},
    }
    (folder / "MLmodel").write_text(yaml.safe_dump({"flavors": {"python_function": pyfunc}}))
    scan = open_sequence("kitti_odometry", sim_root, "00").scan(4)
    loaded = tracking.load_scan_model(str(folder))
    Y = loaded.predict([(scan.points_velo, scan.reflectance)])
    direct = predict_covariances(model, [ScanPreparer(0.8)(scan.points_velo, scan.reflectance)])
    np.testing.assert_allclose(Y, direct, rtol=1e-6)
    assert not marker.exists()
