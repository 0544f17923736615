"""`neucov generate` tells the truth in its exit code and names the real cause in one line:
failed frames (exit 1 with the summary, 0 with --allow-failures), a full disk, a read-only data
root; `--dry-run` reads only and exits 0, every time, on a finished table."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from neucov.generation import job as generate

pytestmark = pytest.mark.slow

SETS = [
    "perturbation.n_trials=4",
    "icp.max_iterations=10",
    "split.n_train=2",
    "split.n_val=1",
    "split.n_test=1",
]


def _args(catalog, *extra):
    args = ["--catalog", str(catalog.file), "generate", "--profile", "test"]
    for s in SETS:
        args += ["--set", s]
    return [*args, *extra]


class _Result:
    def __init__(self, proc: subprocess.CompletedProcess):
        self.exit_code, self.output = proc.returncode, proc.stdout + proc.stderr


def _cli(catalog, *extra, api_url: str):
    """The command in its own process, on the session's Prefect server."""
    cmd = [sys.executable, "-m", "neucov.flows.cli", *_args(catalog, *extra)]
    env = {**os.environ, "PREFECT_API_URL": api_url, "COLUMNS": "250"}
    return _Result(subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env))


def _finish(catalog):
    """Every frame of the plan generated, through the library (no Prefect)."""
    from neucov.config import parse_overrides

    cfg = catalog.config("test", parse_overrides(SETS))
    readers = {s: catalog.open_sequence("sim", s) for s in catalog.sequences("sim")}
    roots = {n: catalog.table_uri(n) for n in generate.TABLES}
    shards, _ = generate.plan(readers, cfg, table_roots=roots)
    generate.record_split_plan(roots, cfg, generate.dataset_candidates(readers, cfg))
    for shard in shards:
        generate.process_shard(readers[shard.sequence], shard, cfg, roots)
    return roots


def test_dry_run_on_a_finished_table_exits_0_every_time(sim_root, catalog_for, tmp_path):
    catalog = catalog_for(sim_root)
    roots = _finish(catalog)
    cmd = [sys.executable, "-m", "neucov.flows.cli", *_args(catalog, "--dry-run")]
    codes, errs, out = [], [], ""
    for _ in range(10):  # two at a time (the machine has two cores)
        procs = [
            subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(2)
        ]
        for p in procs:
            out, err = p.communicate(timeout=120)
            codes.append(p.returncode)
            errs.append(err)
    assert codes == [0] * 20, f"{codes}\n" + "\n".join(e[-500:] for e in errs if e)
    assert "to do: 0 scans" in out
    assert not any("terminate called" in e for e in errs)
    assert {p.name for p in Path(roots["covariances"]).parent.iterdir()} == {
        "covariances", "trials", "configs"
    }  # fmt: skip  # the dry runs made no folder (no failures table: nothing failed)


def test_failed_frames_exit_1_with_their_causes(prefect_harness, sim_copy, catalog_for):
    bad = sim_copy / "sequences" / "00" / "velodyne" / "000012.bin"
    bad.write_bytes(bad.read_bytes()[:-7])
    catalog = catalog_for(sim_copy)
    frames = ("--sequence", "00", "--frames", "11:13")
    run = _cli(catalog, *frames, api_url=prefect_harness)
    assert run.exit_code == 1, run.output
    assert "failed scan 00:12 (load) DataError" in run.output and "000012.bin" in run.output
    assert "1 frame(s) have no row" in run.output and "Traceback" not in run.output
    # A re-run skips the frame that failed from the same inputs: still no row, still exit 1.
    again = _cli(catalog, *frames, api_url=prefect_harness)
    assert again.exit_code == 1 and "skipped scan 00:12 (load) DataError" in again.output
    allowed = _cli(catalog, *frames, "--allow-failures", api_url=prefect_harness)
    assert allowed.exit_code == 0 and "00:12" in allowed.output


#: The CLI with the table writer failing as on a full disk, for the trials and covariances
#: tables (configs is written first, before any shard).
FULL_DISK = """
import errno, sys
import deltalake

def no_space(uri):
    if "/trials" in str(uri) or "/covariances" in str(uri):
        raise OSError(errno.ENOSPC, "No space left on device")

real_merge, real_write = deltalake.DeltaTable.merge, deltalake.write_deltalake

def merge(self, *a, **kw):
    no_space(self.table_uri)
    return real_merge(self, *a, **kw)

def write(uri, *a, **kw):
    no_space(uri)
    return real_write(uri, *a, **kw)

deltalake.DeltaTable.merge, deltalake.write_deltalake = merge, write
from neucov.flows.cli import app
sys.argv[0] = "neucov"
app()
"""


def test_a_full_disk_is_one_line_naming_the_table(prefect_harness, sim_root, catalog_for):
    catalog = catalog_for(sim_root)
    # Threads, several shards: the first write error cancels the shards not yet started.
    args = _args(catalog, "--set", "generation.task_runner=threads", "--set",
                 "generation.shard_size=1", "--set", "generation.max_workers=2")  # fmt: skip
    env = {**os.environ, "PREFECT_API_URL": prefect_harness, "COLUMNS": "250"}
    proc = subprocess.run([sys.executable, "-c", FULL_DISK, *args], capture_output=True,
                          text=True, timeout=300, env=env)  # fmt: skip
    output = proc.stdout + proc.stderr
    assert proc.returncode == 2, output[-3000:]
    [line] = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert "No space left on device" in line and catalog.table_uri("trials") in line
    assert "AttributeError" not in output and "has no attribute 'cancel'" not in output


def _without_root_override() -> list[str]:
    """A command prefix under which a folder's mode stops writes: as root, the kernel lets every
    write through (CAP_DAC_OVERRIDE), so the child drops that capability (setpriv)."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: a read-only mode would not stop writes")
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search", "--"]


def test_a_read_only_data_root_is_one_line_and_dry_run_creates_nothing(
    sim_root, catalog_for, tmp_path
):
    catalog = catalog_for(sim_root, tmp_path / "data")
    data = tmp_path / "data"
    data.mkdir()
    data.chmod(0o555)
    try:
        env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
        base = [*_without_root_override(), sys.executable, "-m", "neucov.flows.cli",
                "--catalog", str(catalog.file), "--data-root", str(data), "generate",
                "--profile", "test"]  # fmt: skip
        dry = subprocess.run([*base, "--dry-run"], capture_output=True, text=True, timeout=120,
                             env=env)  # fmt: skip
        assert dry.returncode == 0, dry.stderr[-2000:]
        assert list(data.iterdir()) == []
        run = subprocess.run(base, capture_output=True, text=True, timeout=120, env=env)
        assert run.returncode == 2, run.stderr[-2000:]
        [line] = [ln for ln in run.stderr.splitlines() if ln.startswith("error:")]
        assert "not writable" in line and str(data) in line
        assert "Permission denied" in line and "Traceback" not in run.stderr
        assert list(data.iterdir()) == []
    finally:
        data.chmod(0o755)
