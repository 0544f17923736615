"""Validation at the door: every bad input gets one clear line (no traceback, non-zero exit)
before any server starts, nothing blocks, and the CLI spells each option one way."""

from __future__ import annotations

import http.server
import os
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from neucov.config import build_config, parse_overrides
from neucov.datasets import KittiOdometryReader, read_poses
from neucov.datasets.kitti_writer import write_scan
from neucov.datasets.reader import check_sequence_name
from neucov.errors import ConfigError, DataError, FrameTimeoutError
from neucov.flows.cli import app

runner = CliRunner()


def _cli(catalog_file: Path, data_root: Path, *args: str, env: dict | None = None):
    return runner.invoke(
        app, ["--catalog", str(catalog_file), "--data-root", str(data_root), *args], env=env
    )


def _one_clear_line(result, *needles: str) -> str:
    """The result failed with one `error:` line holding every needle, and no traceback."""
    assert result.exit_code not in (0, None), result.output
    assert "Traceback" not in result.output, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    for needle in needles:
        assert needle in errors[0], (needle, result.output)
    return errors[0]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# -- sequence names -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["00", "07", "a1", "drive_2-b"])
def test_plain_sequence_names_pass(name):
    assert check_sequence_name(name) == name


def test_an_int_sequence_is_zero_padded():
    assert check_sequence_name(3) == "03"


@pytest.mark.parametrize("name", ["/abs/path", "../../x", "..", "a/b", "a\\b", "", "a b", "x" * 65])
def test_paths_are_not_sequence_names(name):
    with pytest.raises(ConfigError, match="not a path"):
        check_sequence_name(name)


def test_simulate_never_writes_outside_the_dataset(tmp_path, catalog_for):
    catalog = catalog_for(tmp_path / "data" / "sim")
    outside = tmp_path / "outside"
    for bad in (str(outside), "../../outside", "../outside"):
        result = _cli(catalog.file, tmp_path / "data", "simulate", "-p", "test", "-s", bad)
        _one_clear_line(result, repr(bad), "not a path")
    written = [p for p in tmp_path.rglob("*") if p.is_file() and p != catalog.file]
    assert written == [] and not outside.exists()


def test_every_command_that_takes_a_sequence_checks_its_name(sim_root, tmp_path, catalog_for):
    catalog = catalog_for(sim_root)
    for args in (
        ["generate", "-s", "../x"],
        ["info", "sim", "-s", "../x"],
        ["evaluate-kalman", "-s", "../x"],
        ["tune-kalman", "-s", "../x"],
        ["demo", "-s", "../x"],
    ):
        result = _cli(catalog.file, tmp_path / "data", *args)
        _one_clear_line(result, "'../x'", "not a path")
    with pytest.raises(ConfigError, match="not a path"):
        KittiOdometryReader(sim_root, "../" + sim_root.name)
    with pytest.raises(ConfigError, match="not a path"):
        write_scan(tmp_path, "../x", 0, np.zeros((1, 3)), np.zeros(1))
    with pytest.raises(ConfigError, match="sim.sequences"):
        build_config({"sim": {"sequences": ["00", "/etc"]}})


def test_simulate_takes_several_sequences(tmp_path, catalog_for):
    catalog = catalog_for(tmp_path / "data" / "sim")
    args = ["simulate", "-p", "test", "--set", "sim.n_scans=2", "-s", "00", "-s", "b2"]
    result = _cli(catalog.file, tmp_path / "data", *args)
    assert result.exit_code == 0, result.output
    for seq in ("00", "b2"):
        assert len(list((tmp_path / "data" / "sim" / "sequences" / seq).glob("velodyne/*"))) == 2


# -- poses ------------------------------------------------------------------------------------


def _copy(sim_root: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "sim"
    shutil.copytree(sim_root, dst)
    return dst


def _edit_pose_line(poses: Path, index: int, edit) -> None:
    lines = poses.read_text().splitlines()
    T = np.eye(4)
    T[:3, :] = np.array(lines[index].split(), dtype=float).reshape(3, 4)
    T = edit(T)
    lines[index] = " ".join(repr(float(v)) for v in T[:3, :].ravel())
    poses.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("edit", "what"),
    [
        (lambda T: np.diag([2.0, 2.0, 2.0, 1.0]) @ T, "scale 2"),
        (lambda T: np.diag([1.0, 1.0, -1.0, 1.0]) @ T, "mirror"),
        (lambda T: T + np.pad(np.full((3, 3), 1e-5), ((0, 1), (0, 1))), "shear 1e-5"),
    ],
)
def test_a_non_rigid_pose_names_the_file_line_and_frame(sim_root, tmp_path, edit, what):
    root = _copy(sim_root, tmp_path)
    poses = root / "poses" / "00.txt"
    _edit_pose_line(poses, 9, edit)
    with pytest.raises(DataError, match="line 10: the pose is not rigid") as err:
        KittiOdometryReader(root, "00")
    assert err.value.path == poses and err.value.frame == 9, what


def test_rigid_poses_within_float_text_precision_pass(tmp_path):
    """Random rotations written with KITTI's 7 significant digits read back (1e-6 tolerance)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.random(200, random_state=0).as_matrix()
    t = np.random.default_rng(0).normal(0, 300, (200, 3))
    path = tmp_path / "poses.txt"
    path.write_text(
        "".join(
            " ".join(f"{v:.6e}" for v in np.column_stack([r, x]).ravel()) + "\n"
            for r, x in zip(R, t, strict=True)
        )
    )
    assert np.allclose(read_poses(path)[:, :3, :3], R, atol=1e-6)


def test_a_full_4x4_pose_needs_its_last_row(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text(" ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]
                             + ["0", "0", "0", "1"]) + "\n"
                    + " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]
                               + ["0", "0", "1", "1"]) + "\n")  # fmt: skip
    with pytest.raises(DataError, match=r"line 2: the last row .* not \[0, 0, 0, 1\]") as err:
        read_poses(path)
    assert err.value.frame == 1


@pytest.mark.kitti
def test_real_kitti_passes_the_checks_untouched(kitti_root):
    """Every real pose of sequences 00-10 is rigid within the tolerance, and no point of the
    sample's scans is beyond the bound (their farthest is about 80 m)."""
    for path in sorted((kitti_root / "poses").glob("*.txt")):
        T = read_poses(path)
        raw = np.loadtxt(path).reshape(-1, 3, 4)
        assert np.array_equal(T[:, :3, :], raw), path
    reader = KittiOdometryReader(kitti_root, "00")
    for frame in reader.scan_frames:
        raw = np.fromfile(reader.scan_path(frame), dtype="<f4").reshape(-1, 4)
        scan = reader.scan(frame)
        assert scan.n_dropped_out_of_range == 0 and len(scan) == len(raw)


def test_a_binary_poses_file_is_named(sim_root, tmp_path):
    root = _copy(sim_root, tmp_path)
    poses = root / "poses" / "00.txt"
    poses.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(DataError, match="not a text file") as err:
        KittiOdometryReader(root, "00")
    assert err.value.path == poses


# -- scans ------------------------------------------------------------------------------------


def _scan_file(root: Path, frame: int) -> Path:
    return root / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin"


def test_absurd_points_are_dropped_with_a_warning_naming_file_frame_and_count(
    sim_root, tmp_path, caplog
):
    root = _copy(sim_root, tmp_path)
    path = _scan_file(root, 12)
    xyzr = np.fromfile(path, dtype="<f4").reshape(-1, 4).copy()
    xyzr[[3, 50, 77], 0] = 1e30
    xyzr[100, 2] = -2e4
    xyzr[5, 1] = np.nan
    xyzr.tofile(path)
    reader = KittiOdometryReader(root, "00")
    with caplog.at_level("WARNING", logger="neucov.datasets.kitti"):
        scan = reader.scan(12)
    assert scan.n_dropped_out_of_range == 4 and scan.n_dropped_nonfinite == 1
    assert len(scan) == len(xyzr) - 5 and np.abs(scan.points_velo).max() <= 1e4
    kept = np.delete(xyzr, [3, 5, 50, 77, 100], axis=0)
    assert np.array_equal(scan.points_velo, kept[:, :3].astype(np.float64))
    labels = reader.labels(12)
    assert labels is not None and len(labels.semantic) == len(scan)
    message = caplog.records[0].getMessage()
    assert str(path) in message and "frame 12" in message and "1 non-finite" in message
    assert "4 beyond 10000 m" in message


def test_a_scan_with_only_absurd_points_is_refused(sim_root, tmp_path):
    root = _copy(sim_root, tmp_path)
    path = _scan_file(root, 12)
    np.full((10, 4), 1e30, dtype="<f4").tofile(path)
    with pytest.raises(DataError, match="beyond 10000 m") as err:
        KittiOdometryReader(root, "00").scan(12)
    assert err.value.path == path and err.value.frame == 12


def _in_thread(fn, timeout_s: float):
    """fn() in a daemon thread; its result or exception, or 'hung' past timeout_s."""
    box: dict = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as exc:
            box["error"] = exc

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        return "hung"
    return box.get("error", box.get("value"))


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_a_scan_that_is_not_a_regular_file_is_refused_without_opening_it(sim_root, tmp_path, kind):
    root = _copy(sim_root, tmp_path)
    path = _scan_file(root, 12)
    path.unlink()
    os.mkfifo(path) if kind == "fifo" else path.mkdir()
    reader = KittiOdometryReader(root, "00")
    outcome = _in_thread(lambda: reader.scan(12), timeout_s=10)
    assert outcome != "hung", "reading a FIFO scan blocked"
    assert isinstance(outcome, DataError), outcome
    assert outcome.path == path and outcome.frame == 12
    assert ("FIFO" if kind == "fifo" else "directory") in str(outcome)
    assert "not a regular file" in str(outcome)


@pytest.fixture(autouse=True)
def _abandoned_frames_end_with_their_test():
    """A frame abandoned at its time limit may still be running, and Open3D's iteration count
    redirects sys.stdout for its call: it ends before the next test captures output."""
    yield
    for t in threading.enumerate():
        if t.name.startswith("neucov-frame-"):
            t.join(60)


def _config(**generation):
    return build_config(
        {
            "local_map": {"n_prev": 2, "n_next": 1, "scan_voxel_m": 0.5, "edge_policy": "partial"},
            "perturbation": {"n_trials": 4},
            "icp": {"max_iterations": 10},
            "generation": {"task_runner": "sequential", **generation},
        }
    )


def test_a_fifo_scan_becomes_a_failure_and_the_shard_goes_on(sim_root, tmp_path):
    from neucov.generation import job as generate

    root = _copy(sim_root, tmp_path)
    path = _scan_file(root, 12)
    path.unlink()
    os.mkfifo(path)
    reader = KittiOdometryReader(root, "00")
    roots = {name: tmp_path / "tables" / name for name in generate.TABLES}
    shard = generate.Shard("00", (11, 12, 13), ("train", "train", "train"))
    report = _in_thread(lambda: generate.process_shard(reader, shard, _config(), roots), 120)
    assert report != "hung", "a FIFO scan blocked generation"
    assert not isinstance(report, BaseException), report
    assert report.done == 2 and report.failed == 1
    assert "12: " in report.failures[0] and "FIFO" in report.failures[0]


# -- the per-frame time limit -------------------------------------------------------------------


def test_a_frame_blocked_on_a_read_times_out_with_its_stage(tmp_path):
    from neucov.generation.deadline import call_with_timeout

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)

    def process_frame(frame):
        stage = "load"  # noqa: F841 (read from the frame by the time limit)
        return fifo.read_bytes()  # blocks: nobody writes

    t0 = time.perf_counter()
    with pytest.raises(FrameTimeoutError, match="timeout after 0.[3-9]") as err:
        call_with_timeout(process_frame, 0.3, 7)
    assert time.perf_counter() - t0 < 5
    assert err.value.stage == "load" and err.value.frame == 7 and err.value.seconds >= 0.3
    os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))  # lets the abandoned read end
    assert call_with_timeout(lambda f: f * 2, 5.0, 21) == 42
    with pytest.raises(ZeroDivisionError):
        call_with_timeout(lambda f: f / 0, 5.0, 1)


def test_frames_past_the_limit_become_timeout_rows_and_the_run_goes_on(sim_root, tmp_path):
    from neucov.generation import job as generate
    from neucov.sql import connect

    reader = KittiOdometryReader(sim_root, "00")
    roots = {name: tmp_path / "tables" / name for name in generate.TABLES}
    shard = generate.Shard("00", (11, 12), ("train", "train"))
    report = generate.process_shard(reader, shard, _config(frame_timeout_s=1e-4), roots)
    assert report.done == 0 and report.failed == 2
    rows = (
        connect({"failures": roots["failures"]})
        .sql("SELECT frame, stage, error, message FROM failures ORDER BY frame")
        .fetchall()
    )
    assert [r[0] for r in rows] == [11, 12]
    for _frame, stage, error, message in rows:
        assert error == "FrameTimeoutError" and "timeout after" in message
        assert stage in ("load", "local_map", "icp", "baselines")


def test_the_automatic_limit_grows_with_the_trials():
    from neucov.generation.deadline import frame_timeout_s

    paper = build_config({"perturbation": {"n_trials": 1000}})
    assert frame_timeout_s(paper) == 120 + 2.0 * 1000
    drawn = build_config(
        {"perturbation": {"n_trials": 30}, "local_map": {"map_draws": 5, "pose_noise_m": 0.01}}
    )
    assert frame_timeout_s(drawn) == 120 + 2.0 * 150
    assert frame_timeout_s(_config(frame_timeout_s=9.0)) == 9.0
    with pytest.raises(ConfigError, match="generation.frame_timeout_s"):
        build_config({"generation": {"frame_timeout_s": 0}})


# -- configuration ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "needles"),
    [
        (["seed=-1"], ["seed", "-1"]),
        (["local_map.scan_voxel_m=1e-12"], ["local_map.scan_voxel_m", "1e-12"]),
        (["local_map.map_voxel_m=0.0001"], ["local_map.map_voxel_m"]),
        (["icp.max_correspondence_m=1e-9"], ["icp.max_correspondence_m"]),
        (["local_map.n_prev=0", "local_map.n_next=0"], ["n_prev + n_next"]),
        (["perturbation.n_trials=1"], ["perturbation.n_trials", "(got 1)"]),
        (["perturbation.n_trials=100000000"], ["perturbation.n_trials", "1,000,000"]),
        (["perturbation.sigma_m=[1, -1, 1]"], ["perturbation.sigma_m"]),
        (["split.seed=-3"], ["split.seed"]),
        (["sim.n_azimuth=1000000000"], ["sim.n_azimuth", "1000000000"]),
        (["sim.n_beams=1000", "sim.n_azimuth=50000"], ["rays per scan", "50,000,000"]),
        (["sim.n_scans=90000", "sim.speed_mps=20"], ["a drive of", "50,000 m"]),
        (["generation.max_workers=100000"], ["generation.max_workers"]),
        (["perturbation.n_trals=5"], ["did you mean perturbation.n_trials?"]),
        (["icp.engin=open3d"], ["did you mean icp.engine?"]),
        (["perturbation.n_trials=[1"], ["perturbation.n_trials", "'[1'", "not valid YAML"]),
        (["perturbation=1", "perturbation.n_trials=5"], ["perturbation is set to 1"]),
        (["perturbation.n_trials"], ["expected KEY=VALUE"]),
        (["icp..x=1"], ["empty part"]),
    ],
)
def test_bad_settings_are_one_line_naming_the_key(tmp_path, catalog_for, overrides, needles):
    catalog = catalog_for(tmp_path / "sim")
    with pytest.raises(ConfigError) as err:
        catalog.config("test", parse_overrides(overrides))
    assert "\n" not in str(err.value)
    for needle in needles:
        assert needle in str(err.value), (needle, str(err.value))
    args = ["config", "show", "-p", "test"] + [a for o in overrides for a in ("--set", o)]
    _one_clear_line(_cli(catalog.file, tmp_path, *args), needles[0])


def test_the_shipped_profiles_stay_valid(tmp_path, catalog_for):
    catalog = catalog_for(tmp_path / "sim")
    for profile in catalog.profiles:
        catalog.config(profile)


def test_an_unknown_top_level_key_lists_the_sections():
    with pytest.raises(ConfigError, match="unknown key .* known keys: profile, seed, sim"):
        build_config({"perturbaton_x": 1, "zzz": 2})


# -- the catalog -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (b"datasets: {}\nprofiles:\n  test: 5\n", "profile 'test' is 5 (int)"),
        (b"datasets:\n  sim: {type: kitti_odometry, path: 5}\n", "path is 5 (int)"),
        (b"datasets:\n  sim: {type: kitti_odometry, path: x, sequences: 5}\n", "sequences is 5"),
        (b"datasets:\n  sim: {type: folder, path: x, description: [a]}\n", "description is"),
        (b"\x7fELF\x02\x01\x01\x00\x00\x00\xff\xfe\x00\x00binary", "not a text file"),
        (b"datasets: {}\x00\n", "invalid YAML"),
    ],
)
def test_a_catalog_of_bad_types_or_binary_is_one_line_naming_the_file(tmp_path, text, needle):
    path = tmp_path / "data_catalog.yaml"
    path.write_bytes(text)
    _one_clear_line(_cli(path, tmp_path, "config", "show", "-p", "test"), str(path), needle)


# -- command-line values: parsed before any server ------------------------------------------------


@pytest.mark.parametrize(
    ("args", "needles"),
    [
        (["learning-curve", "--sizes", "abc"], ["--sizes 'abc'"]),
        (["learning-curve", "--sizes", "10,0"], ["--sizes", "at least 1"]),
        (["learning-curve", "--seeds", "1,x"], ["--seeds"]),
        (["evaluate-kalman", "--strategies", "bogus"], ["unknown strategy 'bogus'"]),
        (["evaluate-kalman", "--strategies", "fixd,predicted"], ["did you mean fixed?"]),
        (["evaluate-kalman", "--model-uri", "models:/"], ["--model-uri 'models:/'"]),
        (["evaluate-kalman", "--model-uri", "champion"], ["not a model URI"]),
        (["evaluate-model", "--model-uri", "a=runs:/x"], ["expected runs:/RUN_ID/PATH"]),
        (
            ["evaluate-model", "--model-uri", "a=models:/m/1", "--model-uri", "a=models:/n/2"],
            ["given twice"],
        ),  # fmt: skip
        (["tune-kalman", "--gyro", "0.1,abc"], ["--gyro"]),
        (["tune-kalman", "--accel", "-1"], ["--accel", "at least 0"]),
        (["tune-kalman", "--select", "nope"], ["--select 'nope'"]),
        (["tune-kalman", "--model-uri", "x y"], ["not a model URI"]),
        (["train", "--table-version", "trials=3"], ["--table-version 'trials=3'"]),
        (["train", "--table-version", "covariances=x"], ["--table-version"]),
        (["train", "--init-from", "nowhere.pt"], ["--init-from 'nowhere.pt'"]),
        (["train", "--set", "train.epochs=abc"], ["train.epochs"]),
        (["pretrain", "--set", "trian.epochs=3"], ["did you mean train?"]),
    ],
)
def test_bad_values_fail_before_any_server(sim_root, tmp_path, catalog_for, args, needles):
    """A dead PREFECT_API_URL proves the order: the value's error comes first, in seconds."""
    catalog = catalog_for(sim_root)
    env = {"PREFECT_API_URL": f"http://127.0.0.1:{_free_port()}/api"}
    t0 = time.perf_counter()
    result = _cli(catalog.file, tmp_path / "data", *args, "-p", "test", env=env)
    assert time.perf_counter() - t0 < 20
    line = _one_clear_line(result, *needles)
    assert "PREFECT_API_URL" not in line and "temporary Prefect server" not in result.output


def test_good_model_uris_and_table_versions_pass():
    from neucov.flows.cli import _model_uri, _named_model_uris, _parse_versions

    for uri in ("models:/neucov-covariance@champion", "models:/m/3", "models:/m-abc123",
                "runs:/0a1b/model", "file:///tmp/m"):  # fmt: skip
        assert _model_uri(uri) == uri
    assert _named_model_uris(["a=models:/m/1", "models:/n@x"]) == {
        "a": "models:/m/1",
        "models:/n@x": "models:/n@x",
    }
    assert _parse_versions(["3"], {"covariances": None}) == {"covariances": 3}
    assert _parse_versions(["covariances=4"], {"covariances": None}) == {"covariances": 4}


# -- servers that do not answer -----------------------------------------------------------------


def test_a_dead_prefect_api_url_is_one_line_naming_it(sim_root, tmp_path, catalog_for):
    catalog = catalog_for(sim_root)
    url = f"http://127.0.0.1:{_free_port()}/api"
    result = _cli(catalog.file, tmp_path / "data", "train", "-p", "test",
                  env={"PREFECT_API_URL": url})  # fmt: skip
    _one_clear_line(result, f"PREFECT_API_URL {url} does not answer")


class _HealthOnly(http.server.BaseHTTPRequestHandler):
    """An MLflow-like server whose /health answers and whose API fails (its store is down)."""

    def do_GET(self):  # noqa: N802 (http.server's name)
        self.send_response(200 if self.path == "/health" else 503)
        self.end_headers()
        self.wfile.write(b"OK" if self.path == "/health" else b"store unavailable")

    do_POST = do_GET  # noqa: N815

    def log_message(self, *args):
        pass


def test_an_mlflow_server_failing_api_calls_is_one_line_naming_it(sim_root, tmp_path, catalog_for):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _HealthOnly)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    uri = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        catalog = catalog_for(sim_root)
        result = _cli(catalog.file, tmp_path / "data", "train", "-p", "test",
                      env={"MLFLOW_TRACKING_URI": uri})  # fmt: skip
    finally:
        server.shutdown()
    _one_clear_line(result, f"MLflow tracking server {uri}", "HTTP 503")


# -- one spelling per option ---------------------------------------------------------------------


def _commands():
    group = typer.main.get_command(app)

    def walk(cmd, prefix):
        for name, sub in getattr(cmd, "commands", {}).items():
            yield from walk(sub, f"{prefix} {name}".strip())
        if not getattr(cmd, "commands", None):
            yield prefix, cmd

    return list(walk(group, ""))


def test_each_option_has_one_spelling_across_commands():
    seen = 0
    for name, cmd in _commands():
        for param in cmd.params:
            opts = set(param.opts)
            if param.name == "sequence":
                seen += 1
                assert opts == {"--sequence", "-s"}, (name, opts)
                assert param.multiple or name == "demo", (name, "sequences repeat")
            if param.name in ("model_uri", "model") or "--model" in opts:
                assert opts == {"--model-uri"}, (name, opts)
            if param.name == "table_version":
                assert opts == {"--table-version"} and param.multiple, (name, opts)
    assert seen >= 7


def test_info_wraps_descriptions_instead_of_cutting_them(tmp_path, catalog_for):
    catalog = catalog_for(tmp_path / "sim")
    result = runner.invoke(
        app, ["--catalog", str(catalog.file), "--data-root", str(tmp_path), "info"],
        env={"COLUMNS": "100"},
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    words = set(result.output.replace("│", " ").split())
    for entry in catalog.entries.values():
        # A word longer than the column (a path pattern) can only be folded.
        for word in (w for w in entry.description.split() if len(w) < 30):
            assert word in words, (entry.name, word)


@pytest.mark.parametrize(
    "relative",
    [
        "sequences/00/calib.txt",
        "sequences/00/times.txt",
        "poses/00.txt",
        "sequences/00/oxts/data/0000000003.txt",
        "sequences/00/oxts/timestamps.txt",
        "sequences/00/labels/000012.label",
    ],
)
@pytest.mark.parametrize("kind", ["fifo", "binary"])
def test_every_file_a_reader_opens_is_checked_first(sim_root, tmp_path, relative, kind):
    root = _copy(sim_root, tmp_path)
    path = root / relative
    path.unlink()
    if kind == "fifo":
        os.mkfifo(path)
    else:
        path.write_bytes(b"\xff\xfe\x00\x81" * 8)

    def read_everything():
        reader = KittiOdometryReader(root, "00")
        reader.imu()
        reader.labels(12)

    outcome = _in_thread(read_everything, timeout_s=20)
    assert outcome != "hung", f"{relative} as a {kind} blocked the reader"
    assert isinstance(outcome, DataError), outcome
    assert outcome.path == path, (outcome.path, path)
    if kind == "fifo":
        assert "not a regular file" in str(outcome)


def test_an_unknown_profile_or_dataset_suggests_the_close_one(tmp_path, catalog_for):
    catalog = catalog_for(tmp_path / "sim")
    _one_clear_line(
        _cli(catalog.file, tmp_path, "config", "show", "-p", "tset"), "did you mean 'test'?"
    )
    _one_clear_line(
        _cli(catalog.file, tmp_path, "info", "covariance"), "did you mean 'covariances'?"
    )


def test_schedule_checks_its_cron_and_server_first(tmp_path, catalog_for):
    catalog = catalog_for(tmp_path / "sim")
    url = f"http://127.0.0.1:{_free_port()}/api"
    env = {"PREFECT_API_URL": url}
    args = ["schedule", "generate", "-p", "test", "--cron"]
    _one_clear_line(_cli(catalog.file, tmp_path, *args, "bogus", env=env), "--cron 'bogus'")
    bad_sequence = [*args, "0 2 * * *", "-s", "../x"]
    _one_clear_line(_cli(catalog.file, tmp_path, *bad_sequence, env=env), "not a path")
    dead = _cli(catalog.file, tmp_path, *args, "0 2 * * *", env=env)
    _one_clear_line(dead, f"PREFECT_API_URL {url} does not answer")


class _CountingReader(KittiOdometryReader):
    """The real reader, counting the scans it reads."""

    reads: list[int]

    def scan(self, frame):
        self.reads.append(frame)
        return super().scan(frame)


def test_an_abandoned_frame_never_touches_the_next_frames_caches(sim_root):
    from neucov.generation import job as generate
    from neucov.generation.deadline import run_frame
    from neucov.generation.localmap import ProblemBuilder
    from neucov.icp.factory import make_engine

    reader = _CountingReader(sim_root, "00")
    reader.reads = []
    late = _config(frame_timeout_s=1e-4)
    builder = ProblemBuilder(reader, late.local_map, late.seed)
    engine = make_engine(late.icp, 1)
    with pytest.raises(FrameTimeoutError):
        run_frame(generate.process_frame, 11, builder, late, engine)
    for t in threading.enumerate():  # let the abandoned frame finish on its copies
        if t.name.startswith("neucov-frame-"):
            t.join(60)
    assert reader.reads and builder.points == {} and builder.errors == {}
    # In time, the builder keeps the frame's scans: the next frame reads only the new one.
    cfg = _config()
    reader.reads = []
    run_frame(generate.process_frame, 11, builder, cfg, engine)
    window_11 = sorted(set(reader.reads))
    assert window_11 == [9, 10, 11, 12] and sorted(builder.points) == window_11
    reader.reads = []
    run_frame(generate.process_frame, 12, builder, cfg, engine)
    assert reader.reads == [13]


def test_a_folder_that_is_not_a_sequence_name_is_not_a_sequence(sim_root, tmp_path, catalog_for):
    root = _copy(sim_root, tmp_path)
    shutil.copytree(root / "sequences" / "00", root / "sequences" / "00.bak")
    (root / "sequences" / "old run").mkdir()
    catalog = catalog_for(root)
    assert catalog.sequences("sim") == ["00"] == catalog.require_sequences("sim")


def test_a_table_is_not_a_sequence_dataset(sim_root, tmp_path, catalog_for):
    catalog = catalog_for(sim_root)
    for command in ("simulate", "generate", "evaluate-kalman", "train"):
        result = _cli(
            catalog.file, tmp_path / "data", command, "-p", "test", "--dataset", "failures"
        )
        _one_clear_line(result, "'failures' is a delta_table, not a sequence dataset")
    assert not (tmp_path / "data" / "tables").exists()


def test_a_command_exit_code_passes_through_the_error_handler(tmp_path, catalog_for):
    catalog = catalog_for(tmp_path / "nowhere")
    env = {"PREFECT_API_URL": f"http://127.0.0.1:{_free_port()}/api"}
    result = _cli(catalog.file, tmp_path, "doctor", env=env)
    assert result.exit_code == 1 and "fail prefect" in result.output
    assert "unexpected" not in result.output and "Traceback" not in result.output


def test_a_pose_far_beyond_any_earth_coordinate_is_refused(sim_root, tmp_path):
    root = _copy(sim_root, tmp_path)
    poses = root / "poses" / "00.txt"
    _edit_pose_line(poses, 4, lambda T: T + np.pad([[0, 0, 0, 1e300]], ((0, 3), (0, 0))))
    with pytest.raises(DataError, match=r"line 5: translation .* is beyond 1e\+07 m") as err:
        KittiOdometryReader(root, "00")
    assert err.value.frame == 4


def test_a_sequence_without_scans_offers_no_frames_and_no_crash(sim_root, tmp_path, catalog_for):
    root = _copy(sim_root, tmp_path)
    shutil.copytree(root / "sequences" / "00", root / "sequences" / "01")
    shutil.copy(root / "poses" / "00.txt", root / "poses" / "01.txt")
    shutil.rmtree(root / "sequences" / "01" / "velodyne")
    catalog = catalog_for(root)
    ok = _cli(catalog.file, tmp_path / "data", "generate", "-p", "test", "-s", "00", "--dry-run")
    assert ok.exit_code == 0, ok.output
    only_01 = ["generate", "-p", "test", "-s", "01", "--dry-run"]
    _one_clear_line(_cli(catalog.file, tmp_path / "data", *only_01), "nothing to do")


def test_outliers_in_a_neighbour_no_longer_fail_its_window(sim_root, tmp_path):
    from neucov.generation import job as generate

    root = _copy(sim_root, tmp_path)
    path = _scan_file(root, 12)
    xyzr = np.fromfile(path, dtype="<f4").reshape(-1, 4).copy()
    xyzr[::500, :3] = 1e30
    xyzr.tofile(path)
    reader = KittiOdometryReader(root, "00")
    roots = {name: tmp_path / "tables" / name for name in generate.TABLES}
    shard = generate.Shard("00", (11, 12, 13), ("train", "train", "train"))
    report = generate.process_shard(reader, shard, _config(), roots)
    assert (report.done, report.failed) == (3, 0), report.failures


def test_fingerprinting_a_fifo_scan_does_not_block(sim_root, tmp_path):
    """Re-runs and `info covariances --dataset` hash the scans of every frame they look at."""
    from neucov.generation import job as generate

    root = _copy(sim_root, tmp_path)
    path = _scan_file(root, 12)
    path.unlink()
    os.mkfifo(path)
    reader = KittiOdometryReader(root, "00")
    outcome = _in_thread(lambda: generate.scan_fingerprint(reader, 12), timeout_s=10)
    assert outcome == "not-a-file"
    assert generate.scan_fingerprint(reader, 11) not in ("not-a-file", "missing")
