"""The training-to-selection examples run top to bottom, and the CI gate propagates its exit code.

Every example runs in a subprocess inside a temporary directory, so nothing is
written into the repository.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
# `torchrl-aops` is installed next to the interpreter running the tests.
ENV["PATH"] = str(Path(sys.executable).parent) + os.pathsep + ENV.get("PATH", "")
TIMEOUT = 120


def _run(args: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        args, cwd=cwd, env={**ENV, **env}, capture_output=True, text=True, timeout=TIMEOUT
    )


def _example(name: str, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    out = _run([sys.executable, str(EXAMPLES / name), *args], cwd)
    assert out.returncode == 0, out.stderr[-3000:]
    return out


pytestmark = pytest.mark.slow  # the examples' end-to-end scripts (CI runs them)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, list[str]]:
    """Run `select_after_training.py` once (shorter training); its run folder and stdout lines."""
    cwd = tmp_path_factory.mktemp("select_after_training")
    out = _example(
        "select_after_training.py",
        cwd,
        "--run-dir",
        "run",
        "--total-frames",
        "3000",
        "--save-every",
        "750",
        "--dataset-frames",
        "1000",
        "--budget",
        "6",
        "--fqe-steps",
        "300",
    )
    return cwd / "run", out.stdout.splitlines()


def test_select_after_training(trained):
    run_dir, lines = trained
    rec = [line for line in lines if line.startswith("recommended checkpoint: ")]
    assert len(rec) == 1, lines
    path = Path(rec[0].removeprefix("recommended checkpoint: ").split(" (")[0])
    assert path.parent == (run_dir / "checkpoints").resolve() and path.is_dir()
    assert len(list((run_dir / "checkpoints").glob("checkpoint-*"))) == 4
    report = Path(next(line for line in lines if line.startswith("report: ")).split(": ", 1)[1])
    assert report.is_file() and report.parent == (run_dir / "selection").resolve()
    assert (run_dir / "dataset" / "buffer_metadata.json").is_file()


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_ci_evaluate_gate_passes_then_fails(trained, tmp_path):
    run_dir, _ = trained
    script = str(EXAMPLES / "ci" / "evaluate.sh")
    gate = dict(
        RUN_DIR=str(run_dir),
        OUT=str(tmp_path / "gate"),
        BUDGET="4",
        FQE_STEPS="200",
        NUM_STATES="100",
    )
    summary = tmp_path / "step_summary.md"  # what GitHub Actions shows on the job's page
    ok = _run(["bash", script], tmp_path, **gate, FAIL_BELOW="0", GITHUB_STEP_SUMMARY=str(summary))
    assert ok.returncode == 0, ok.stderr[-3000:]
    recommended = Path(ok.stdout.strip().splitlines()[-1])
    assert recommended.parent == (run_dir / "checkpoints").resolve() and recommended.is_dir()
    assert "evaluate.sh: PASS" in ok.stderr
    assert (tmp_path / "gate" / "report.json").is_file()
    assert summary.read_text().startswith(f"### torchrl-aops: deploy `{recommended.name}@")
    # No checkpoint beats a bar of 1e9: the gate's own exit code (4), said as such.
    none = _run(["bash", script], tmp_path, **gate, MUST_BEAT="1e9", CONFIDENCE="0.9")
    assert none.returncode == 4, none.stderr[-3000:]
    assert "evaluate.sh: FAIL, no checkpoint beats 1e9 with probability 0.9" in none.stderr
    # Same OUT: the run resumes (no new episodes) and the gate now fails with exit code 1.
    bad = _run(["bash", script], tmp_path, **gate, FAIL_BELOW="1e9")
    assert bad.returncode == 1, bad.stderr[-3000:]
    assert "FAIL: recommended checkpoint's posterior mean" in bad.stderr
    # A bad input is exit code 2, not a pass.
    err = _run(["bash", script], tmp_path, **gate, CHECKPOINT_DIR=str(tmp_path / "nope"))
    assert err.returncode == 2 and "Expected `checkpoint_dir`" in err.stderr
    # An env that does not exist is bad input, not "below the gate" (failed before: exit 1
    # and "FAIL, the recommended checkpoint is below ...").
    typo = _run(
        ["bash", script],
        tmp_path,
        **{**gate, "OUT": str(tmp_path / "gate-typo")},
        ENV_NAME="gymnasium:CartPole-v9",
    )
    assert typo.returncode == 2, typo.stderr[-3000:]
    assert "evaluate.sh: ERROR, bad input" in typo.stderr and "FAIL" not in typo.stderr
    assert "Traceback" not in typo.stderr


def test_trainer_hook(tmp_path):
    out = _example("trainer_hook.py", tmp_path, "--total-frames", "2400")
    logged = [line for line in out.stdout.splitlines() if "aops/num_candidates=" in line]
    assert len(logged) == 3, out.stdout  # 2400 frames / (100 per batch * 8 batches)
    assert "aops/posterior_mean=" in logged[-1] and "aops/num_rollouts=6" in logged[-1]
    assert "recommended snapshot: frames-" in out.stdout


def test_discrete_gymnasium(tmp_path):
    out = _example(
        "discrete_gymnasium.py",
        tmp_path,
        "--total-frames",
        "3000",
        "--num-candidates",
        "4",
        "--budget",
        "6",
        "--fqe-steps",
        "300",
    )
    assert "Hamming distances" in out.stdout and "(torch.int64)" in out.stdout
    assert out.stdout.count("-> recommend dqn-") == 6
    assert "choice: dqn-" in out.stdout
