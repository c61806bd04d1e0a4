"""The torchrl-aops CLI through typer's CliRunner, and a real SIGKILL + --resume."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from aops_helpers import (
    cartpole_cli,
    write_run_inputs,
)
from typer.testing import CliRunner

from torchrl_aops.workflow.cli import EXIT_NONE_QUALIFIES, app
from torchrl_aops.workflow.rundir import SNAPSHOT_FILE
from torchrl_aops.workflow.state.store import StateCorruptError, read_state

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
FACTORY = str(ROOT / "tests" / "aops_helpers.py") + ":make_policy"
FQE_OPTS = [
    "--fqe-option",
    "num_steps=150",
    "--fqe-option",
    "hidden_sizes=[16]",
    "--fqe-option",
    "num_bootstrap=2",
    "--fqe-option",
    "min_steps=50",
]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_run_inputs(tmp_path_factory.mktemp("inputs"))


def _select_args(inputs, out, budget=5, env="gymnasium:CartPole-v1", extra=()):
    return cartpole_cli(inputs, out, budget, env, extra=[*FQE_OPTS, *extra], fqe=())


def _invoke(args):
    return CliRunner().invoke(app, args)


def test_select_writes_report_and_prints_path(inputs, tmp_path):
    out = tmp_path / "out"
    res = _invoke(_select_args(inputs, out, budget=5))
    assert res.exit_code == 0, res.output
    path = Path(res.stdout.strip().splitlines()[-1])
    assert path.is_dir() and path.parent == inputs / "ckpt"
    assert "skipped: checkpoint-000000099999" in res.stderr
    table = [line for line in res.stderr.splitlines() if line[:2] in ("  ", "* ")]
    assert table[0].split()[:3] == ["candidate", "posterior", "P(best)"]
    assert len(table) == 1 + 4 and sum(line.startswith("* ") for line in table) == 1
    report = json.loads((out / "report.json").read_text())
    assert report["num_candidates"] == 4 and report["num_rollouts"] == 5
    assert sum(c["num_rollouts"] for c in report["candidates"]) == 5
    assert (out / "report.png").stat().st_size > 1000
    assert str(inputs / "ckpt" / report["recommendation"]["path"]) == str(path)

    # CI gate: no new rollouts (same budget), exit 1 below the threshold, 0 above.
    high = _invoke(_select_args(inputs, out, budget=5, extra=["--resume", "--fail-below", "1e9"]))
    assert high.exit_code == 1 and "FAIL: recommended checkpoint's posterior mean" in high.stderr
    low = _invoke(_select_args(inputs, out, budget=5, extra=["--resume", "--fail-below", "-1e9"]))
    assert low.exit_code == 0, low.output

    rep = _invoke(["report", str(out), "--top", "1"])
    assert rep.exit_code == 0 and rep.stdout.strip() == str(path)
    assert "others: posterior mean" in rep.stderr  # the rest, in one line


def test_selector_options_reach_the_selector_and_bad_ones_are_refused_at_once(inputs, tmp_path):
    out = tmp_path / "out"
    extra = ["--selector-option", "sqrt_beta=3", "--selector-option",
             'priors={"nugget": [0.3, 2.0]}', "--return-noise", "homoscedastic"]  # fmt: skip
    res = _invoke(_select_args(inputs, out, budget=2, extra=extra))
    assert res.exit_code == 0, res.output
    recorded = read_state(out / "state.db")["config"]["selector_kwargs"]
    assert recorded["sqrt_beta"] == 3.0 and recorded["noise"] == "homoscedastic"
    assert recorded["priors"]["nugget"] == [0.3, 2.0]
    config = torch.load(out / SNAPSHOT_FILE, weights_only=True)["state_dict"]["config"]
    assert config["sqrt_beta"] == 3.0  # the selector that ran
    for bad, says in ((["sqrt_bta=3"], "sqrt_bta"), (["sqrt_beta=-1"], "sqrt_beta"),
                      (["seed=4"], "seed set by --seed"), (["noise"], "KEY=VALUE"),
                      (["noise=pooled"], "noise set by --return-noise")):  # fmt: skip
        args = [x for b in bad for x in ("--selector-option", b)]
        res = _invoke(_select_args(inputs, tmp_path / "refused", budget=1, extra=args))
        assert res.exit_code == 2 and "--selector-option" in res.output, res.output
        assert says in " ".join(res.output.split()), res.output
        assert not (tmp_path / "refused").exists()  # refused before any work


def test_return_noise_reaches_the_selector_and_must_match_on_resume(inputs, tmp_path):
    out = tmp_path / "out"
    res = _invoke(_select_args(inputs, out, budget=2, extra=["--return-noise", "homoscedastic"]))
    assert res.exit_code == 0, res.output
    state = read_state(out / "state.db")
    assert state["config"]["selector_kwargs"] == {"noise": "homoscedastic"}
    snapshot = torch.load(out / SNAPSHOT_FILE, weights_only=True)  # the selector that ran
    assert snapshot["state_dict"]["config"]["noise"] == "homoscedastic"
    # The default is not written down (runs of before the flag resume unchanged) ...
    res = _invoke(_select_args(inputs, out, budget=2, extra=["--resume"]))
    assert res.exit_code == 2
    assert "--ope-trust or --return-noise of the resumed run" in res.output
    # ... and naming it is the same as leaving it out.
    res = _invoke(
        _select_args(inputs, tmp_path / "b", budget=1, extra=["--return-noise", "pooled"])
    )
    assert res.exit_code == 0, res.output
    assert read_state(tmp_path / "b" / "state.db")["config"]["selector_kwargs"] == {}


def test_fqe_and_fingerprint_commands(inputs, tmp_path):
    common = [
        str(inputs / "ckpt"),
        "--policy-factory",
        FACTORY,
        "--dataset",
        str(inputs / "data"),
        "--out",
        str(tmp_path),
    ]
    res = _invoke(["fqe", *common, "--gamma", "0.9", *FQE_OPTS])
    assert res.exit_code == 0, res.output
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 4 and all(len(line.split("\t")) == 3 for line in lines)
    assert (tmp_path / "fqe.json").is_file()
    res = _invoke(["fingerprint", *common, "--num-states", "40"])
    assert res.exit_code == 0, res.output
    d = json.loads((tmp_path / "distances.json").read_text())
    assert len(d["ids"]) == 4 and len(d["distances"]) == 4


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (["--env", "bogus"], "Invalid value for '--env'"),
        (["--policy-factory", "no_such_module:fn"], "Invalid value for '--policy-factory'"),
        (["--stop-when-confident", "2"], "Expected --stop-when-confident in (0, 1], got 2.0"),
        (["--gamma", "1.5"], "Expected --gamma in [0, 1), got 1.5"),
        (["--fqe-option", "oops"], "expected KEY=VALUE"),
        (["--fqe-option", "no_such_option=1"], "the settings are: gamma, num_steps,"),
        (["--fqe-option", "num_steps=0"], "expected `num_steps` to be an integer >= 1, got 0"),
        (["--fqe-option", "seed=3"], "expected seed set by --seed, got seed=3 here"),
        (["--backend", "slurm"], "expected one of thread, process, ray, got 'slurm'"),
        (["--address", "auto"], "--address needs --backend ray"),
        (["--connect-timeout", "5"], "--connect-timeout needs --backend ray"),
        (["--overwrite"], "needs --record-mcap"),
        (["--ope-trust", "bogus"], "expected one of shared, support, outlier, support+outlier"),
        (["--trust-feature", "bogus"], "expected one of excess, action, disagreement"),
        (["--return-noise", "loud"], "expected one of heteroscedastic, homoscedastic, pooled"),
        (["--ope", "fqe,dice"], "Expected --ope to be distinct names among ('fqe', 'model')"),
        (["--model-option", "num_members=1"], "num_members"),
        (["--trust-feature", "disagreement"], "Expected --ope to include 'model'"),
        (["--tolerance", "-1"], "Expected --tolerance to be a finite number >= 0"),
        (["--tolerance", "nan"], "Expected --tolerance to be a finite number >= 0"),
        (["--stop-rule", "bogus"], "expected one of bayes, anytime, got 'bogus'"),
        (["--stop-rule", "anytime"], "Expected --return-bounds (the least and most"),
        (["--return-bounds", "1"], "expected LOW,HIGH (two numbers"),
        (["--return-bounds", "5,1"], "Expected --return-bounds as two finite numbers low < high"),
        (["--stop-when-confident", "nan"], "Expected --stop-when-confident in (0, 1]"),
    ],
)
def test_bad_arguments_give_one_clear_line(inputs, tmp_path, change, message):
    args = _select_args(inputs, tmp_path / "out", budget=1)
    flag = change[0]
    if flag in args and flag != "--fqe-option":
        i = args.index(flag)
        args[i : i + 2] = change
    else:
        args += change
    res = _invoke(args)
    assert res.exit_code == 2
    assert message in res.output
    assert "Traceback" not in res.output
    assert sum(line.startswith("Error") for line in res.output.splitlines()) == 1


def test_stop_when_confident_with_a_tolerance_stops_early_and_says_on_what(inputs, tmp_path):
    # CartPole's discounted returns (gamma 0.99) lie in [0, 100]: within 60 of the best is
    # soon certain to the GP, while the anytime rule needs far more than 8 episodes for it.
    stop = ["--stop-when-confident", "0.95", "--tolerance", "60"]
    res = _invoke(_select_args(inputs, tmp_path / "bayes", budget=8, extra=stop))
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "bayes" / "report.json").read_text())
    meta = report["metadata"]
    assert meta["stop_reason"] == "confident" and report["num_rollouts"] < 8
    assert meta["stop"]["tolerance"] == 60.0 and meta["stop"]["stop_rule"] == "bayes"
    assert meta["stop"]["probability_good"] >= 0.95
    assert "stopped: P(within 60 of the best) >= 0.95" in res.stderr
    anytime = [*stop, "--stop-rule", "anytime", "--return-bounds", "0,100"]
    res = _invoke(_select_args(inputs, tmp_path / "anytime", budget=8, extra=anytime))
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "anytime" / "report.json").read_text())
    assert report["metadata"]["stop_reason"] is None and report["num_rollouts"] == 8
    assert report["metadata"]["stop"]["stop_rule"] == "anytime"


def test_missing_checkpoint_dir_and_report_without_run(inputs, tmp_path):
    res = _invoke(
        _select_args(inputs, tmp_path / "out", budget=1)[:1]
        + [str(tmp_path / "nope")]
        + _select_args(inputs, tmp_path / "out", budget=1)[2:]
    )
    assert res.exit_code == 2 and res.stderr.startswith("Error: Expected `checkpoint_dir`")
    res = _invoke(["report", str(tmp_path / "empty")])
    assert res.exit_code == 2 and "run `select` first" in res.stderr


def _observations(out: Path) -> list[dict]:
    return read_state(out / "state.db")["observations"]


def test_sigkill_then_resume_loses_and_duplicates_nothing(inputs, tmp_path):
    out = tmp_path / "out"
    budget = 40
    slow = str(ROOT / "tests" / "aops_helpers.py") + ":slow_env"
    args = _select_args(inputs, out, budget=budget, env=slow)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(
        [sys.executable, "-c", "from torchrl_aops.workflow.cli import main; main()", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 240  # start-up and FQE first; slow on a loaded machine
        while time.monotonic() < deadline:
            try:
                if len(_observations(out)) >= 3:
                    break
            except (FileNotFoundError, sqlite3.Error, StateCorruptError):
                pass
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    before = _observations(out)
    assert 3 <= len(before) < budget
    # The snapshot the resume starts from reflects every return but possibly the last one.
    snap = torch.load(out / "selector.pt", weights_only=True)
    assert len(before) - 1 <= snap["observations"] <= len(before)
    res = _invoke(_select_args(inputs, out, budget=budget, env=slow, extra=["--resume"]))
    assert res.exit_code == 0, res.output
    after = _observations(out)
    assert len(after) == budget
    assert after[: len(before)] == before  # nothing recorded before the kill was lost or changed
    assert len({o["id"] for o in after}) == budget and len({o["seed"] for o in after}) == budget
    report = json.loads((out / "report.json").read_text())
    assert report["num_rollouts"] == budget
    assert sum(len(c["returns"]) for c in report["candidates"]) == budget
    # The posterior after every return, the one before the kill's too (written on resume).
    assert [t["step"] for t in report["trace"]] == list(range(1, budget + 1))


def _select_process(args, env):
    return subprocess.Popen(
        [sys.executable, "-m", "torchrl_aops.workflow.cli", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _comparable(report: dict) -> dict:
    """What must not depend on kills: the pick, the posterior and every return."""
    return {
        "recommendation": report["recommendation"],
        "candidates": [
            {k: c[k] for k in ("name", "posterior_mean", "posterior_std", "returns")}
            for c in report["candidates"]
        ],
        "trace": report["trace"],
    }


@pytest.mark.slow  # a kill and a resume
@pytest.mark.serial  # the kill lands a fixed time into the running episode
def test_sigkill_mid_episode_then_resume_gives_the_uninterrupted_report(inputs, tmp_path):
    # Failed before the fix: an episode killed before its return was run again with a fresh
    # seed on resume, so the returns and the posterior differed from an uninterrupted run's.
    budget = 8
    slow = str(ROOT / "tests" / "aops_helpers.py") + ":slow_env"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    env["PYTHONWARNINGS"] = "ignore"
    # The reference runs in a fresh process too (this test process's torch settings may
    # differ from a fresh one's, which changes FQE's last bits).
    ref = tmp_path / "uninterrupted"
    done = _select_process(_select_args(inputs, ref, budget=budget, env=slow), env)
    assert done.wait(300) == 0
    out = tmp_path / "killed"
    for kill_at in (2, 5):  # two kills, each while an episode runs (just after a return)
        extra = ["--resume"] if (out / "state.db").exists() else []
        proc = _select_process(_select_args(inputs, out, budget=budget, env=slow, extra=extra), env)
        try:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                try:
                    if len(_observations(out)) >= kill_at:
                        break
                except (FileNotFoundError, sqlite3.Error, StateCorruptError):
                    pass
                assert proc.poll() is None, "the run ended before it could be killed"
                time.sleep(0.01)
            time.sleep(0.03)  # the next episode has its seed and is running
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == -signal.SIGKILL
        assert len(_observations(out)) < budget
    final = _select_process(
        _select_args(inputs, out, budget=budget, env=slow, extra=["--resume"]), env
    )
    assert final.wait(300) == 0

    def returns(run):
        return [(o["candidate"], o["seed"], o["value"]) for o in _observations(run)]

    assert len(returns(out)) == budget
    assert returns(out) == returns(ref)
    killed, uninterrupted = (json.loads((d / "report.json").read_text()) for d in (out, ref))
    assert _comparable(killed) == _comparable(uninterrupted)


# ---------------------------------------------- exit codes, stdout, faults


def _run_cli(args, **kwargs):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    env.pop("TORCHRL_AOPS_DEBUG", None)
    return subprocess.run(
        [sys.executable, "-m", "torchrl_aops.workflow.cli", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
        **kwargs,
    )


def test_real_process_stdout_is_only_the_recommended_path(inputs, tmp_path):
    # Failed before the fix: two torchrl INFO lines with ANSI codes came first on stdout.
    res = _run_cli(_select_args(inputs, tmp_path / "out", budget=2))
    assert res.returncode == 0, res.stderr
    (line,) = res.stdout.splitlines()
    assert Path(line).parent == inputs / "ckpt"
    assert "\x1b[" not in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize(
    ("env", "message"),
    [
        ("gymnasium:NoSuchEnv-v9", "Could not build the env 'gymnasium:NoSuchEnv-v9'"),
        ("tests/aops_helpers.py:not_an_env", "to build a TorchRL env (EnvBase), got dict"),
        (
            "tests/aops_helpers.py:env_factory_raising_oserror",
            "Error: [Errno 2] No such file or directory: '/dev/simulator0'",
        ),
        (
            "gymnasium:Acrobot-v1",
            "Expected the dataset's observation 'observation' to have the shape (6,)",
        ),
    ],
)
def test_bad_env_is_a_clean_exit_2_before_any_expensive_step(inputs, tmp_path, env, message):
    # Failed before the fix: tracebacks with exit 1 (the "gate failed" code), some after FQE.
    out = tmp_path / "out"
    res = _invoke(_select_args(inputs, out, budget=2, env=env))
    assert res.exit_code == 2, res.output
    assert message in res.stderr and "Traceback" not in res.output
    assert not out.exists()  # refused before any step: nothing written


def test_bad_env_in_a_real_process_exits_2_and_a_rerun_is_not_poisoned(inputs, tmp_path):
    out = tmp_path / "out"
    res = _run_cli(_select_args(inputs, out, budget=2, env="gymnasium:CartPole-v9"))
    assert res.returncode == 2, res.stderr
    assert res.stderr.count("Error: ") == 1 and "Traceback" not in res.stderr
    assert res.stdout == ""
    ok = _invoke(_select_args(inputs, out, budget=2))  # same OUT, no --resume
    assert ok.exit_code == 0, ok.output


def test_out_that_is_a_file_or_read_only_is_exit_2(inputs, tmp_path):
    plain = tmp_path / "plain"
    plain.write_text("not a directory")
    res = _invoke(_select_args(inputs, plain, budget=1))
    assert res.exit_code == 2 and "is a file" in res.stderr, res.output
    if os.geteuid() == 0:  # root writes anywhere chmod allows: use a read-only file system
        read_only = Path("/proc/torchrl-aops-out")
    else:
        (tmp_path / "ro").mkdir(mode=0o500)
        read_only = tmp_path / "ro" / "out"
    res = _invoke(_select_args(inputs, read_only, budget=1))
    assert res.exit_code == 2 and "to be a writable directory" in res.stderr, res.output
    assert "Traceback" not in res.output


def test_fail_below_nan_is_refused(inputs, tmp_path):
    # Failed before the fix: `posterior_mean < nan` is always False, so the gate always passed.
    res = _invoke(_select_args(inputs, tmp_path / "out", budget=1, extra=["--fail-below", "nan"]))
    assert res.exit_code == 2 and "expected a finite number, got nan" in res.output


def test_internal_error_is_exit_3_with_traceback_only_with_debug(inputs, tmp_path, monkeypatch):
    from torchrl_aops.workflow.run import steps

    def bug(*args, **kwargs):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(steps.SelectionRun, "prepare", bug)
    res = _invoke(_select_args(inputs, tmp_path / "out", budget=1))
    assert res.exit_code == 3 and "Internal error: ZeroDivisionError" in res.stderr
    assert "Traceback" not in res.output
    res = _invoke(["--debug", *_select_args(inputs, tmp_path / "out", budget=1)])
    assert res.exit_code == 3 and "Traceback" in res.stderr


# ------------------------------------------------- quiet by default, --version

_BUFFER_LOADER = """
def load():
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl_aops.workflow.datasets import load_dataset
    td = load_dataset({data!r})
    rb = ReplayBuffer(storage=LazyTensorStorage(len(td)))  # torchrl logs this at INFO
    rb.extend(td)
    return rb
"""


@pytest.mark.slow  # two real selects
def test_host_info_logs_only_with_verbose_and_never_in_colour_or_on_stdout(inputs, tmp_path):
    # Failed before the fix: torchrl, imported after the CLI set its logging up, replaced the
    # handler; "[torchrl][INFO] Initialized LazyTensorStorage ..." came on stdout, in colour.
    loader = tmp_path / "loader.py"
    loader.write_text(_BUFFER_LOADER.format(data=str(inputs / "data")))
    args = ["fingerprint", str(inputs / "ckpt"), "--policy-factory", FACTORY, "--dataset"]
    args += [f"{loader}:load", "--num-states", "20"]
    quiet = _run_cli([*args, "--out", str(tmp_path / "a")])
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stdout.splitlines() == [
        f"4 candidates; distances written to {tmp_path / 'a'}/distances.json"
    ]
    assert "INFO" not in quiet.stderr and "\x1b[" not in quiet.stderr
    loud = _run_cli(["--verbose", *args, "--out", str(tmp_path / "b")])
    assert loud.returncode == 0, loud.stderr
    assert "torchrl INFO: Initialized LazyTensorStorage" in loud.stderr
    assert "INFO" not in loud.stdout and "\x1b[" not in loud.stderr + loud.stdout


def test_version():
    from torchrl_aops import __version__

    res = _invoke(["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"torchrl-aops {__version__}"


# ------------------------------------------------------ CI summaries


def test_report_formats_and_the_github_step_summary(inputs, tmp_path):
    out, summary = tmp_path / "out", tmp_path / "summary.md"
    summary.write_text("earlier step\n")
    res = CliRunner().invoke(
        app, _select_args(inputs, out, budget=3), env={"GITHUB_STEP_SUMMARY": str(summary)}
    )
    assert res.exit_code == 0, res.output
    report = json.loads((out / "report.json").read_text())
    rec = report["recommendation"]
    written = summary.read_text()
    assert written.startswith("earlier step\n### torchrl-aops: deploy `")  # appended
    assert f"deploy `{rec['name']}`" in written and f"**{rec['posterior_mean']:.4g}**" in written
    rows = [line for line in written.splitlines() if line.startswith("| ")]
    assert len(rows) == 1 + 4  # header and the four candidates
    assert sum("**→**" in line for line in rows) == 1
    (marked,) = [line for line in rows if "**→**" in line]
    assert f"| {rec['name']} |" in marked

    md = _invoke(["report", str(out), "--format", "markdown", "--top", "1"])
    assert md.exit_code == 0, md.output
    assert md.stdout.startswith(f"### torchrl-aops: deploy `{rec['name']}`")
    assert "other candidates (all in `report.json`)" in md.stdout  # --top 1 leaves some out
    as_json = _invoke(["report", str(out), "--format", "json"])
    assert as_json.exit_code == 0
    assert json.loads(as_json.stdout) == json.loads((out / "report.json").read_text())
    assert json.loads(as_json.stdout)["candidates"] == report["candidates"]
    bad = _invoke(["report", str(out), "--format", "html"])
    assert bad.exit_code == 2 and "expected one of text, markdown, json" in bad.output


def _table(stderr):
    """The summary table's lines, through its decision line."""
    lines = [x for x in stderr.splitlines() if not x.startswith(("skipped: ", "warning: "))]
    return lines[: 1 + next(i for i, x in enumerate(lines) if x.startswith("Decision: "))]


def test_must_beat_gates_the_deploy_with_its_own_exit_code(inputs, tmp_path):
    out = tmp_path / "out"
    # CartPole returns are at most ~10 here (gamma 0.9): nobody clears 1e6.
    res = _invoke(_select_args(inputs, out, budget=2) + ["--must-beat", "1e6"])
    assert res.exit_code == EXIT_NONE_QUALIFIES, res.output
    assert "NONE QUALIFIES: no candidate has P(value > 1e+06) >= 0.95" in res.stderr
    assert "recommended None" not in res.stderr and "none qualifies; the posterior" in res.stderr
    assert res.stdout.strip() == ""
    written = json.loads((out / "report.json").read_text())
    deploy = written["metadata"]["deploy"]
    assert deploy["qualifies"] is False and len(deploy["probability_above"]) == 4
    assert [r["probability_above"] for r in written["candidates"]] == deploy["probability_above"]
    assert written["recommendation"]["qualifies"] is False
    table = _table(res.stderr)
    assert "P(>1e+06)" in table[0] and "P(best)" in table[0] and len(table) == 1 + 4 + 1
    decided = "Decision: rule mean, must beat 1e+06 with P >= 0.95: none qualifies"
    assert table[-1].startswith(decided) and "expected regret" in table[-1]
    # `report` later: the same table, decision, JSON, and the same exit code.
    again = _invoke(["report", str(out)])
    assert again.exit_code == EXIT_NONE_QUALIFIES and again.stdout == ""
    assert _table(again.stderr) == table
    assert json.loads((out / "report.json").read_text()) == written
    md = _invoke(["report", str(out), "--format", "markdown"])
    assert md.exit_code == 0 and md.stdout.startswith(
        "### torchrl-aops: none qualifies (P(value > 1e+06) >= 0.95)"
    )
    assert "| P(>1e+06) |" in md.stdout and "**→**" not in md.stdout
    # A bar every candidate clears for sure: the deploy rule picks among them.
    res = _invoke(
        _select_args(inputs, out, budget=3, extra=["--resume"])
        + ["--must-beat", "-1e6", "--deploy", "lcb"]
    )
    assert res.exit_code == 0, res.output
    written = json.loads((out / "report.json").read_text())
    deploy = written["metadata"]["deploy"]
    assert deploy["qualifies"] is True and deploy["rule"] == "lcb"
    assert [r["probability_above"] for r in written["candidates"]] == deploy["probability_above"]
    assert written["recommendation"]["index"] == deploy["candidate"]
    # Everyone clears the bar, so the pick is the rule's over all of them: the highest bound.
    rows = written["candidates"]
    assert all(p == 1.0 for p in deploy["probability_above"])
    lcb = [r["posterior_mean"] - 1.6448536 * r["posterior_std"] for r in rows]
    assert deploy["candidate"] == max(range(len(rows)), key=lcb.__getitem__)
    assert res.stdout.strip().startswith(str(inputs / "ckpt"))
    again = _invoke(["report", str(out)])
    assert again.exit_code == 0 and again.stdout == res.stdout  # the path the run deployed
    assert _table(again.stderr) == _table(res.stderr)
    assert json.loads((out / "report.json").read_text()) == written
    md = _invoke(["report", str(out), "--format", "markdown"])
    assert md.stdout.startswith(f"### torchrl-aops: deploy `{deploy['name']}`")
    assert "Decision: rule `lcb` at confidence 0.95, must beat -1e+06 with P >= 0.95: " in md.stdout
