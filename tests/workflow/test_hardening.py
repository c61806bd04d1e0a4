"""Issue 34, hardening round three: each case through the real `torchrl-aops` process.

1. an unwritable `$GITHUB_STEP_SUMMARY` never changes the gate's answer;
2. too few transitions for an off-policy estimate are refused, few are a warning;
3. seeds are bounded at the door; 5. a damaged `state.db` is exit 2 naming it;
6. after retract + resume each step is in the trace and the logger once;
7. `--logger-dir` is checked before any work; 8. `release` says what it changed;
9. `--model-option` without `--ope model` is refused; 10. errors name the flag;
11. `report` reads a run another process holds; 12. a lost distances file is rebuilt;
and the error tree: a bug of ours (an internal `KeyError`) is exit 3, not 2.

(Case 4, the hook's `load_state_dict` with other settings, is in test_hook.py.)
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from aops_helpers import (
    TINY_FQE,
    cartpole_cli,
    dir_bytes,
    invoke_cli,
    write_checkpoints,
    write_dataset,
)

from torchrl_aops.workflow.cli import EXIT_DATA, EXIT_INTERNAL, EXIT_NONE_QUALIFIES
from torchrl_aops.workflow.state.store import SelectionStore, read_state

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
HELPERS = str(ROOT / "tests" / "aops_helpers.py")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
ENV.pop("GITHUB_STEP_SUMMARY", None)


def _select(inputs: Path, out: Path, budget: int, *extra: str, data: str = "data") -> list[str]:
    return cartpole_cli(inputs, out, budget, extra=extra, fqe=TINY_FQE, data=data)


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torchrl_aops.workflow.cli", *args]
    return subprocess.run(
        cmd, capture_output=True, text=True, env=env or ENV, timeout=300, cwd=ROOT
    )


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """Inputs; `select --budget 0` (zero/) and `--budget 2` (base/) on 3 candidates."""
    root = tmp_path_factory.mktemp("hardening")
    write_checkpoints(root / "ckpt", num=3)
    write_dataset(root / "data", frames=300)
    res = invoke_cli(*_select(root, root / "zero", 0))
    assert res.exit_code == 0, res.output
    shutil.copytree(root / "zero", root / "base")  # FQE and fingerprints cached
    res = invoke_cli(*_select(root, root / "base", 2, "--resume"))
    assert res.exit_code == 0, res.output
    return root


@pytest.fixture
def out(prepared, tmp_path):
    dest = tmp_path / "out"
    shutil.copytree(prepared / "base", dest)
    return dest


# ------------------------------------------------ 1. the summary never changes the answer


def test_an_unwritable_step_summary_is_a_warning_and_the_answer_stands(prepared, out, monkeypatch):
    # Failed before the fix: exit 2 after the whole budget, "[Errno 21] Is a directory",
    # nothing on stdout (and 2 in place of 4 with --must-beat).
    picks = tuple(f"checkpoint-{n:012d}" for n in (100, 200, 300))
    folder = out.parent / "summary-dir"
    folder.mkdir()
    res = _cli(
        *_select(prepared, out, 2, "--resume"), env={**ENV, "GITHUB_STEP_SUMMARY": str(folder)}
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().endswith(picks)
    assert "Warning: the job summary GITHUB_STEP_SUMMARY=" in res.stderr, res.stderr
    assert "the result stands" in res.stderr
    # the warning comes before the budget is spent: the first line of the run's output
    assert res.stderr.index("GITHUB_STEP_SUMMARY") < res.stderr.index("recommended")
    (out.parent / "no").write_text("a file, not a directory")
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", str(out.parent / "no" / "s.md"))
    gate = invoke_cli(*_select(prepared, out, 2, "--resume", "--must-beat", "1e9"))
    assert gate.returncode == EXIT_NONE_QUALIFIES, gate.stderr
    assert "NONE QUALIFIES" in gate.stderr and gate.stdout == ""
    assert "GITHUB_STEP_SUMMARY" in gate.stderr
    monkeypatch.setenv("GITHUB_STEP_SUMMARY", str(out.parent / "summary.md"))  # writable
    ok = invoke_cli(*_select(prepared, out, 2, "--resume"))
    assert ok.returncode == 0 and ok.stdout.strip().endswith(picks), ok.stderr
    assert "### torchrl-aops" in (out.parent / "summary.md").read_text()


# ----------------------------------------------------------- 2. enough data for OPE


def test_too_few_transitions_are_refused_before_any_work_and_few_are_a_warning(prepared, tmp_path):
    # Failed before the fix: 5 transitions gave confident FQE estimates in silence.
    write_dataset(prepared / "tiny", frames=5)
    out = tmp_path / "tiny-out"
    res = _cli(*_select(prepared, out, 1, data="tiny"))
    assert res.returncode == EXIT_DATA, res.stderr
    assert "Expected at least 32 transitions in --dataset" in res.stderr, res.stderr
    assert "got 5" in res.stderr and not out.exists()
    report = json.loads((prepared / "base" / "report.json").read_text())
    assert report["metadata"]["data_transitions"] == 300
    assert "fewer than 1000" in report["metadata"]["warnings"][0]
    table = invoke_cli("report", str(prepared / "base"))
    assert "warning: the offline data holds 300 transitions" in table.stderr


def test_the_estimators_refuse_a_handful_of_transitions_in_python():
    from aops_helpers import make_env, make_policy
    from torchrl.envs.utils import RandomPolicy

    from torchrl_aops.errors import TooLittleDataError
    from torchrl_aops.offline.fqe import FQE
    from torchrl_aops.offline.model_based import ModelBasedOPE

    env = make_env()
    data = env.rollout(5, RandomPolicy(env.action_spec), break_when_any_done=False)
    with pytest.raises(TooLittleDataError, match="at least 32 transitions in `data`.*got 5"):
        FQE([make_policy()], gamma=0.9).fit(data)
    with pytest.raises(TooLittleDataError, match="got 5"):
        ModelBasedOPE([make_policy()], gamma=0.9).fit(data)


# ---------------------------------------------------------------- 3. seeds at the door


def test_a_seed_whose_episode_seeds_would_not_fit_is_refused_at_the_door(prepared, tmp_path):
    # Failed before the fix: refused after FQE and fingerprints, naming a derived seed.
    out = tmp_path / "seed-out"
    res = _cli(*_select(prepared, out, 1, "--seed", "100000000000000"))
    assert res.returncode == EXIT_DATA and "--seed" in res.stderr, res.stderr
    assert "less than or equal to 42947" in res.stderr and not out.exists()
    ckpt, data = str(prepared / "ckpt"), str(prepared / "data")
    factory = f"{HELPERS}:make_policy"
    res = invoke_cli("fqe", ckpt, "--policy-factory", factory, "--dataset", data, "--out", str(out),
                  "--seed", "-1")  # fmt: skip
    assert res.returncode == EXIT_DATA and "--seed" in res.stderr


# ------------------------------------------------------------ 5. a damaged state file


def test_a_truncated_state_is_exit_2_naming_the_file_and_left_as_it_is(prepared, out):
    # Failed before the fix: exit 3, "database disk image is malformed. This is a bug".
    state = out / "state.db"
    with open(state, "r+b") as f:
        f.truncate(state.stat().st_size // 2)
    before = dir_bytes(out, locks=False)
    cid = read_state(prepared / "base" / "state.db")["candidates"][0]["id"]
    for run, args in (
        (_cli, ["status", str(out)]),
        (invoke_cli, ["report", str(out)]),
        (invoke_cli, ["observe", str(out), cid, "1.0", "--unplanned"]),
        (invoke_cli, ["suggest", str(out)]),
        (invoke_cli, _select(prepared, out, 2, "--resume")),
    ):
        res = run(*args)
        assert res.returncode == EXIT_DATA, (args[0], res.stderr)
        assert f"Selection state {state} cannot be read" in res.stderr, res.stderr
        assert "Traceback" not in res.stderr and dir_bytes(out, locks=False) == before, args[0]


# ----------------------------------------------------- 6. retract, resume: steps once


def test_after_retract_and_resume_each_step_is_logged_once_and_the_retraction_shows(
    prepared, out, tmp_path
):
    # Failed before the fix: the step after the retraction repeated one in the trace and
    # in the logger's series; the report's trace did not mark the retracted return.
    logs = tmp_path / "logs"
    log = ["--logger", "csv", "--logger-dir", str(logs), "--exp-name", "e"]
    first = read_state(out / "state.db")["observations"][0]["id"]
    assert invoke_cli("retract", str(out), first).returncode == 0
    res = _cli(*_select(prepared, out, 3, "--resume", *log))
    assert res.returncode == 0, res.stderr
    report = json.loads((out / "report.json").read_text())
    steps = [t["step"] for t in report["trace"]]
    assert steps == [1, 2, 3, 4], steps  # 2 returns, 1 retracted, then 2 more for budget 3
    assert [t["observation_id"] for t in report["trace"] if t.get("retracted")] == [first]
    assert report["trace"][-1]["budget_used"] == 3  # the retracted return is not counted
    assert report["metadata"]["retractions"] == 1 and report["num_rollouts"] == 3
    with open(logs / "e" / "scalars" / "aops" / "posterior_mean.csv") as f:
        logged = [int(row[0]) for row in csv.reader(f)]
    assert logged == sorted(set(logged)), logged
    assert "1 return(s) retracted" in invoke_cli("report", str(out)).stderr


# ------------------------------------------------ 7. --logger-dir before any work


def test_a_logger_dir_under_a_file_is_refused_before_any_work(prepared, tmp_path):
    (tmp_path / "f").write_text("a file")
    out = tmp_path / "logdir-out"
    res = _cli(
        *_select(prepared, out, 1, "--logger", "csv", "--logger-dir", str(tmp_path / "f" / "l"))
    )
    assert res.returncode == EXIT_DATA and "--logger-dir" in res.stderr, res.stderr
    assert "is not a directory" in res.stderr and not out.exists()


# --------------------------------------------------------- 8. release says what it did


def test_releasing_a_slot_twice_says_it_changed_nothing(prepared, tmp_path):
    out = tmp_path / "zero"
    shutil.copytree(prepared / "zero", out)
    slot = invoke_cli("suggest", str(out), "--n", "1").stdout.split("\t")[1]
    assert "released 1 slot(s)" in invoke_cli("release", str(out), slot).stderr
    before = dir_bytes(out, locks=False)
    again = _cli("release", str(out), slot)
    assert again.returncode == 0 and again.stdout == ""
    assert "released 0 slot(s); 1 released before, unchanged" in again.stderr
    assert dir_bytes(out, locks=False) == before


# --------------------------------------------- 9, 10. settings that would be ignored


def test_model_options_without_the_model_and_a_changed_noise_name_their_flags(prepared, out):
    res = _cli(*_select(prepared, out.parent / "m", 1, "--model-option", "num_steps=10"))
    assert res.returncode == EXIT_DATA and "--model-option" in res.stderr, res.stderr
    assert "would be ignored" in res.stderr and not (out.parent / "m").exists()
    before = dir_bytes(out, locks=False)
    res = invoke_cli(*_select(prepared, out, 2, "--resume", "--return-noise", "homoscedastic"))
    assert res.returncode == EXIT_DATA, res.stderr
    assert "--ope-trust or --return-noise of the resumed run" in res.stderr, res.stderr
    assert dir_bytes(out, locks=False) == before


def test_nan_observations_are_refused_naming_the_dataset(prepared, tmp_path):
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    rb = write_dataset(tmp_path / "clean", frames=300)
    td = rb[:]
    td["observation"][7, 0] = float("nan")
    bad = ReplayBuffer(storage=LazyTensorStorage(300))
    bad.extend(td)
    bad.dumps(prepared / "nan")
    res = _cli(*_select(prepared, tmp_path / "nan-out", 1, data="nan"))
    assert res.returncode == EXIT_DATA, res.stderr
    assert "Expected finite observations in --dataset" in res.stderr, res.stderr


# ------------------------------------------- 11, 12. reading a live run, lost distances


def test_report_reads_a_run_that_another_process_holds(out):
    # Failed before the fix: `report` failed at once on the lock of the running `select`.
    before = dir_bytes(out, locks=False)
    with SelectionStore(out / "state.db"):  # holds the lock, as a running `select` does
        res = _cli("report", str(out))
        assert res.returncode == 0, res.stderr
    assert read_state(out / "state.db") is not None
    assert {k: v for k, v in dir_bytes(out, locks=False).items() if k.startswith("state")} == {
        k: v for k, v in before.items() if k.startswith("state")
    }


def test_a_deleted_distances_file_is_written_again_by_select_resume(prepared, out):
    # Failed before the fix: every command refused the run for good.
    (lost,) = out.glob("state.db.distances.*.npy")
    content = lost.read_bytes()
    lost.unlink()
    assert invoke_cli("status", str(out)).returncode == EXIT_DATA
    res = _cli(*_select(prepared, out, 2, "--resume"))
    assert res.returncode == 0, res.stderr
    assert lost.read_bytes() == content  # the same fingerprints give the same file
    assert invoke_cli("status", str(out)).returncode == 0


# ------------------------------------------------------------------ the error tree


def test_an_internal_keyerror_is_a_bug_exit_3_not_the_users_mistake(out, monkeypatch):
    from torchrl_aops.workflow import operator

    def broken(*_a, **_k):
        return {}["no such key"]  # a bug of ours: a bare KeyError

    monkeypatch.setattr(operator, "status", broken)
    res = invoke_cli("status", str(out))
    assert res.returncode == EXIT_INTERNAL, res.output
    assert "Internal error: KeyError" in res.stderr and "This is a bug" in res.stderr


def test_the_error_trees_errors_are_exit_2(out, monkeypatch):
    from torchrl_aops.errors import DataError
    from torchrl_aops.workflow import operator

    def refused(*_a, **_k):
        raise DataError("Expected `x` to be good, got bad.")

    monkeypatch.setattr(operator, "status", refused)
    res = invoke_cli("status", str(out))
    assert res.returncode == EXIT_DATA and res.stderr.startswith("Error: Expected `x`")
