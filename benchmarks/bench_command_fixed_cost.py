"""Fixed cost of one `neucov generate` command: one KITTI-layout frame (the simulator's), 2
trials, the process-pool runner with one worker. Counts the temporary Prefect servers the
command starts (uvicorn processes below it, sampled every 0.1 s) and its wall time.

    python benchmarks/bench_command_fixed_cost.py [--old-tree DIR]

--old-tree: a plain copy of an older commit (`git archive C | tar -x -C DIR`), run the same way
side by side (its `neucov` and top-level `flows` come first on PYTHONPATH).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
from service_utils import descendants  # noqa: E402


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def run(tree: Path, work: Path, label: str) -> dict:
    catalog = work / "data_catalog.yaml"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PREFECT_", "NEUCOV_"))}
    env.update(PYTHONPATH=str(tree), PREFECT_HOME=str(work / f"ph-{label}"), OMP_NUM_THREADS="1")
    args = [sys.executable, "-m", "neucov.flows.cli", "--catalog", str(catalog), "--data-root",
            str(work / f"data-{label}"), "generate", "--profile", "test", "-s", "00"]  # fmt: skip
    for item in ("split.n_train=1", "split.n_val=0", "split.n_test=0", "perturbation.n_trials=2",
                 "generation.task_runner=processes", "generation.max_workers=1"):  # fmt: skip
        args += ["--set", item]
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, cwd=tree, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip
    servers: set[int] = set()
    while proc.poll() is None:
        servers |= {p for p in descendants(proc.pid) if "uvicorn" in _cmdline(p)}
        time.sleep(0.1)
    wall = time.perf_counter() - t0
    out = proc.stdout.read()
    shard = re.findall(r"done=1 failed=0 skipped=0 ([\d.]+) s", out)
    return {
        "label": label,
        "rc": proc.returncode,
        "wall_s": wall,
        "servers": len(servers),
        "shard_s": float(shard[0]) if shard else float("nan"),
        "errors": sum("ERROR" in line or "Traceback" in line for line in out.splitlines()),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--old-tree", type=Path)
    parser.add_argument("--repeats", type=int, default=2)
    a = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        from neucov.sim import SimConfig, simulate_sequence

        simulate_sequence(
            work / "sim", "00", SimConfig(n_scans=12, seed=0, n_beams=32, n_azimuth=512)
        )
        text = (REPO / "data_catalog.yaml").read_text()
        (work / "data_catalog.yaml").write_text(
            text.replace("path: ${data_root}/sim", f"path: {work / 'sim'}")
        )
        trees = [("current", REPO)] + ([("old", a.old_tree)] if a.old_tree else [])
        print(
            "| tree | run | exit | wall s | temporary servers | shard s | ERROR/traceback lines |"
        )
        print("|---|---|---|---|---|---|---|")
        for i in range(a.repeats):
            for label, tree in trees:
                r = run(tree, work, f"{label}{i}")
                print(f"| {label} | {i + 1} | {r['rc']} | {r['wall_s']:.1f} | {r['servers']} | "
                      f"{r['shard_s']:.1f} | {r['errors']} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
