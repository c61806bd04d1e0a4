"""The core package alone (no extras) in a fresh virtual environment runs the quick start."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_core_install_without_extras_runs_the_quick_start(tmp_path):
    # Failed before the fix: rich (cli extra) and scipy (undeclared) were missing, so the
    # quick start's `import torchrl_aops` raised ModuleNotFoundError.
    core = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = [re.split(r"[<>=!~ ;\[]", d, maxsplit=1)[0] for d in core]
    # The versions installed here (same wheels, from pip's cache), nothing else.
    pins = [f"{n}=={version(n).split('+')[0]}" for n in names]
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)  # no system packages
    py = venv / "bin" / "python"
    pip = [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check"]
    subprocess.run([*pip, *pins], check=True, timeout=900)
    subprocess.run([*pip, "--no-deps", str(ROOT)], check=True, timeout=600)
    check = subprocess.run(
        [str(py), "-m", "pip", "check"], capture_output=True, text=True, timeout=120
    )
    assert check.returncode == 0, check.stdout + check.stderr
    res = subprocess.run(
        [str(py), str(ROOT / "examples" / "quickstart.py")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("deploy policy ")
    # No extra was needed, and none leaked in.
    leaked = subprocess.run(
        [
            str(py),
            "-c",
            "import importlib.util as u; print(u.find_spec('typer'), u.find_spec('gymnasium'))",
        ],
        capture_output=True,
        text=True,
    )
    assert leaked.stdout.strip() == "None None"
