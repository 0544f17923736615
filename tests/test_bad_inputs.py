"""Bad input gets a clear message naming the file, frame and value, and a non-zero exit where
nothing was done; a crafted checkpoint is refused instead of running its code."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from neucov.datasets import KittiOdometryReader
from neucov.errors import ConfigError, DataError
from neucov.flows.catalog import Catalog
from neucov.flows.cli import app

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _cli(catalog_file: Path, data_root: Path, *args: str):
    return runner.invoke(
        app, ["--catalog", str(catalog_file), "--data-root", str(data_root), *args]
    )


# -- the catalog --------------------------------------------------------------------------------


def test_yaml_syntax_error_names_the_file_and_line(tmp_path):
    path = tmp_path / "data_catalog.yaml"
    path.write_text("datasets:\n  sim: {type: kitti_odometry, path: [unclosed\nprofiles: {}\n")
    with pytest.raises(ConfigError, match=r"data_catalog.yaml: line \d+, column \d+: invalid YAML"):
        Catalog.load(path)
    result = _cli(path, tmp_path, "info")
    assert result.exit_code == 2 and "invalid YAML" in result.output
    assert "Traceback" not in result.output


def test_a_tab_in_the_catalog_is_named(tmp_path):
    path = tmp_path / "data_catalog.yaml"
    path.write_text("datasets:\n\tsim: {type: folder, path: x}\n")
    with pytest.raises(ConfigError, match="tabs") as err:
        Catalog.load(path)
    assert str(path) in str(err.value) and "line 2" in str(err.value)


def test_a_dataset_given_as_a_plain_string(tmp_path):
    path = tmp_path / "data_catalog.yaml"
    path.write_text("datasets:\n  kitti: /data/kitti\nprofiles: {}\n")
    with pytest.raises(ConfigError, match="dataset 'kitti' is '/data/kitti'") as err:
        Catalog.load(path)
    assert "type: kitti_odometry" in str(err.value) and str(path) in str(err.value)


def test_info_and_generate_on_a_missing_dataset_path_fail(tmp_path, catalog_for):
    catalog = catalog_for(tmp_path / "nowhere")
    for args in (["info", "sim"], ["generate", "--profile", "test"]):
        result = _cli(catalog.file, tmp_path / "data", *args)
        assert result.exit_code == 2, (args, result.output)
        assert "does not exist" in result.output and "nowhere" in result.output


def test_generate_on_an_empty_dataset_fails_before_any_server(tmp_path, catalog_for):
    (tmp_path / "empty" / "sequences").mkdir(parents=True)
    catalog = catalog_for(tmp_path / "empty")
    result = _cli(catalog.file, tmp_path / "data", "generate", "--profile", "test")
    assert result.exit_code == 2 and "no sequence under" in result.output, result.output
    assert "temporary Prefect server" not in result.output


def test_unknown_sequence_lists_the_available_ones(sim_root, catalog_for, tmp_path):
    catalog = catalog_for(sim_root)
    result = _cli(catalog.file, tmp_path / "data", "generate", "--profile", "test", "-s", "99")
    assert result.exit_code == 2
    assert "no sequence 99" in result.output and "available: 00" in result.output


@pytest.mark.parametrize(
    ("frames", "message"),
    [("50:10", "FIRST must be >= 0 and <= LAST"), ("100:200", "has scans of frames 0..29 only")],
)
def test_frame_ranges_that_select_nothing(sim_root, catalog_for, tmp_path, frames, message):
    catalog = catalog_for(sim_root)
    args = ["generate", "--profile", "test", "-s", "00", "--frames", frames]
    result = _cli(catalog.file, tmp_path / "data", *args)
    assert result.exit_code == 2 and message in result.output, result.output


# -- the sequence files -------------------------------------------------------------------------


def _copy(sim_root: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "sim"
    shutil.copytree(sim_root, dst)
    return dst


def test_singular_tr_in_calib(sim_root, tmp_path):
    root = _copy(sim_root, tmp_path)
    calib = root / "sequences" / "00" / "calib.txt"
    lines = [
        "Tr: " + " ".join(["0"] * 12) if line.startswith("Tr:") else line
        for line in calib.read_text().splitlines()
    ]
    calib.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"Tr .* is not a rotation and translation: det\(R\) = 0"):
        KittiOdometryReader(root, "00")
    with pytest.raises(DataError) as err:
        KittiOdometryReader(root, "00")
    assert err.value.path == calib


def test_nan_pose_names_file_line_and_frame(sim_root, tmp_path):
    root = _copy(sim_root, tmp_path)
    poses = root / "poses" / "00.txt"
    lines = poses.read_text().splitlines()
    lines[7] = " ".join(["nan"] + lines[7].split()[1:])
    poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match="line 8: non-finite pose") as err:
        KittiOdometryReader(root, "00")
    assert err.value.path == poses and err.value.frame == 7 and "frame 7" in str(err.value)


def test_empty_reference_scan_fails_at_load_naming_the_file(sim_root, tmp_path):
    root = _copy(sim_root, tmp_path)
    scan = root / "sequences" / "00" / "velodyne" / "000012.bin"
    scan.write_bytes(np.full((5, 4), np.nan, dtype=np.float32).tobytes())
    reader = KittiOdometryReader(root, "00")
    with pytest.raises(DataError, match="no point with finite coordinates") as err:
        reader.scan(12)
    assert err.value.path == scan and err.value.frame == 12


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_non_finite_sigma_is_refused(value, catalog_for, sim_root):
    from neucov.config import parse_overrides

    catalog = catalog_for(sim_root)
    with pytest.raises(ConfigError, match="perturbation.sigma_m") as err:
        catalog.config("test", parse_overrides([f"perturbation.sigma_m=[1.0, {value}, 1.0]"]))
    assert "finite" in str(err.value)


# -- checkpoints: never run code when loading ---------------------------------------------------


class _Payload:
    """What a crafted checkpoint carries: an object whose unpickling runs code."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_crafted_checkpoint_is_refused_and_runs_nothing(tmp_path):
    from neucov.learning import checkpoint as ckpt
    from neucov.learning.checkpoint import load_weights
    from neucov.learning.warmstart import checkpoint_state_dict

    marker = tmp_path / "code-ran"
    crafted = tmp_path / "last.pt"
    torch.save({"model": {"w": torch.zeros(2)}, "x": _Payload(marker)}, crafted)
    # The payload is real: an unrestricted load runs it.
    torch.load(crafted, weights_only=False)
    assert marker.exists()
    marker.unlink()
    for load in (ckpt.load_checkpoint, checkpoint_state_dict, load_weights):
        with pytest.raises(DataError, match="refused to load") as err:
            load(crafted)
        assert str(crafted) in str(err.value)
        assert not marker.exists()


def test_init_from_a_file_that_is_not_a_neucov_checkpoint(tmp_path):
    from neucov.learning.warmstart import checkpoint_state_dict

    other = tmp_path / "other.pt"
    torch.save([1, 2, 3], other)
    with pytest.raises(DataError, match="not a neucov checkpoint") as err:
        checkpoint_state_dict(other)
    assert str(other) in str(err.value)


def test_training_checkpoints_still_round_trip_with_weights_only(tmp_path):
    """The RNG states are stored as tensors and plain lists, so a real checkpoint loads."""
    import random

    from neucov.learning import checkpoint as ckpt

    np.random.seed(3)
    random.seed(4)
    torch.manual_seed(5)
    ckpt.save_atomic({"model": {"w": torch.ones(1)}, "rng": ckpt.rng_states()}, tmp_path / "x.pt")
    expected = (np.random.random(), random.random(), torch.rand(1).item())
    ckpt.restore_rng_states(ckpt.load_checkpoint(tmp_path / "x.pt")["rng"])
    assert (np.random.random(), random.random(), torch.rand(1).item()) == expected
