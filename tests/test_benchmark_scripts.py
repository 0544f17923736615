"""Every benchmark script (and the study's measurement scripts) still imports what it
uses: each answers --help (a renamed library function once broke one unnoticed, since no test
runs the benchmarks themselves)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((REPO / "benchmarks").glob("*.py")) + [
    REPO / "scripts/study_more_test_sequences.py",
    REPO / "scripts/map_draws_noise.py",
    REPO / "scripts/error_sources.py",
    REPO / "scripts/kitti_deployment.py",
    REPO / "scripts/paper_ablation.py",
    REPO / "scripts/voxel_grids.py",
]


@pytest.mark.parametrize("script", SCRIPTS, ids=[s.name for s in SCRIPTS])
def test_benchmark_script_answers_help(script):
    proc = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage" in proc.stdout.lower()


def test_kitti_deployment_takes_a_logged_model():
    proc = subprocess.run(
        [sys.executable, str(REPO / "scripts/kitti_deployment.py"), "--help"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "--model" in proc.stdout and "--tracking-uri" in proc.stdout
