"""Per-scan progress of a generation run: counted by the shard tasks, seen by the command."""

import multiprocessing
import os
import pty
import re
import subprocess
import sys

import pytest

from neucov import tables
from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.flows import scan_progress
from neucov.generation import job as generate

CFG = {
    "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
    "perturbation": {"n_trials": 4},
    "icp": {"max_iterations": 10},
    "split": {"n_train": 6, "n_val": 2, "n_test": 2},
    "generation": {"shard_size": 5, "task_runner": "sequential"},
}


def test_the_count_advances_per_scan_while_rows_land_per_shard(sim_root, tmp_path, monkeypatch):
    folder = tmp_path / "progress"
    folder.mkdir()
    monkeypatch.setenv(scan_progress.ENV, str(folder))
    cfg = build_config(CFG)
    reader = KittiOdometryReader(sim_root, "00")
    roots = {n: str(tmp_path / "tables" / n) for n in generate.TABLES}
    [shard] = generate.plan({"00": reader}, cfg, ["00"], {"00": (5, 9)})[0]
    tick = scan_progress.shard_counter(shard.sequence, shard.shard_id)
    seen = []

    def watch(n: int) -> None:
        tick(n)
        rows = generate.rows_written(roots, ["00"])
        seen.append((scan_progress.scans_finished(folder), rows))

    generate.process_shard(reader, shard, cfg, roots, progress=watch)
    # The watcher sees every scan as it finishes; the tables get the shard's rows at its end.
    assert seen == [(i, 0) for i in range(1, 6)]
    assert tables.read(roots["covariances"], "covariances").num_rows == 5
    # A second attempt of the same shard starts from zero: nothing is counted twice.
    again = scan_progress.shard_counter(shard.sequence, shard.shard_id)
    assert scan_progress.scans_finished(folder) == 0
    report = generate.process_shard(reader, shard, cfg, roots, progress=again)
    again(report.skipped)
    assert (report.skipped, scan_progress.scans_finished(folder)) == (5, 5)


def _count_in_child(sequence: str, shard_id: str, n: int) -> None:
    tick = scan_progress.shard_counter(sequence, shard_id)
    for _ in range(n):
        tick(1)


def test_worker_processes_count_into_the_commands_folder(tmp_path, monkeypatch):
    monkeypatch.setenv(scan_progress.ENV, str(tmp_path))
    ctx = multiprocessing.get_context("spawn")  # as a process pool starts its workers
    procs = [ctx.Process(target=_count_in_child, args=("00", f"s{i}", 3 + i)) for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0]
    assert scan_progress.scans_finished(tmp_path) == 3 + 4


def test_no_counter_without_a_watching_command(tmp_path, monkeypatch):
    monkeypatch.delenv(scan_progress.ENV, raising=False)
    assert scan_progress.shard_counter("00", "a") is None
    monkeypatch.setenv(scan_progress.ENV, str(tmp_path / "elsewhere"))  # a remote worker
    assert scan_progress.shard_counter("00", "a") is None


BAR_END = re.compile(r"remaining (?:\x1b\[[0-9;]*m)*[-:0-9]+(?:\x1b\[[0-9;]*m)*")


@pytest.mark.services
@pytest.mark.slow
def test_the_commands_bar_counts_scans_and_log_lines_print_above_it(
    sim_root, catalog_for, tmp_path
):
    """`neucov generate` on a terminal (a pty), shards of 3 scans in a worker process: the bar
    shows counts between shard ends, and no log line is written onto the bar's line."""
    catalog = catalog_for(sim_root)
    args = [sys.executable, "-m", "neucov.flows.cli", "--catalog", str(catalog.file)]
    args += ["--data-root", str(tmp_path / "data"), "generate", "--sequence", "00"]
    args += ["--profile", "test", "--frames", "5:12"]
    sets = ["perturbation.n_trials=40", "generation.shard_size=3"]
    sets += ["generation.task_runner=processes", "generation.max_workers=1"]
    for item in sets:
        args += ["--set", item]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "NEUCOV_"))}
    env.update(
        PREFECT_HOME=str(tmp_path / "prefect_home"),
        PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="240",
        COLUMNS="160",
        TERM="xterm",
    )
    master, slave = pty.openpty()
    proc = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, env=env)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(timeout=60) == 0, b"".join(chunks)[-3000:].decode(errors="replace")
    text = b"".join(chunks).decode(errors="replace")
    plain = re.sub(r"\x1b\[[0-9;?]*[a-zA-Z]", "", text)
    counts = {int(m) for m in re.findall(r"(\d+)/8 scans", plain)}
    shard_ends = {0, 3, 6, 8}
    assert counts - shard_ends, f"the bar moved only at shard ends: {sorted(counts)}"
    assert 8 in counts
    # After the bar's text comes a redraw (\r, an escape) or the end of a line, never a log line.
    glued = [text[m.end() : m.end() + 40] for m in BAR_END.finditer(text)]
    glued = [g for g in glued if g and g[0] not in "\r\n\x1b"]
    assert not glued, glued[:3]
    assert "Flow run" in plain  # Prefect's lines were printed (above the bar)
