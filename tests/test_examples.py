"""Every example runs top to bottom."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
FAST = ["quickstart.py"]


@pytest.mark.parametrize("name", FAST)
def test_example_runs(name):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / name)], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "deploy policy" in out.stdout


def test_demo_prints_a_table():
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "torchrl_aops.selection.demo",
            "--experiments",
            "2",
            "--policies",
            "12",
            "--budget",
            "10",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "A-OPS (GP+UCB+OPE)" in out.stdout and "OPE alone" in out.stdout


@pytest.mark.slow
def test_combined_kernel_example_runs(tmp_path):
    """The combined-kernel example on the tiny test zoo (built in a temporary cache)."""
    env = dict(
        os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", TORCHRL_AOPS_CACHE=str(tmp_path)
    )
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / "combined_kernel.py"), "--seeds", "2"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "fingerprint + steps" in out.stdout and "simple regret" in out.stdout
