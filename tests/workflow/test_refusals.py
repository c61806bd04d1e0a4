"""Issue 26, hardening round two: each case a real `torchrl-aops` process.

1. a return the selector refuses is refused by `observe` (and a bad entry can be retracted);
2. `--record-mcap` never replaces an existing file unless `--overwrite`;
3. `suggest --n` is capped, a batch is reserved whole or not at all, slots can be released;
5. an error inside a user's `module:function` is that function's error (exit 2, not 3);
6. `--record-mcap DIR` and 7. a parent that cannot be made are refused before any work.

(Case 4, a Ray address that hangs, is in tests/integrations/test_ray.py.)
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from aops_helpers import dir_bytes, invoke_cli, write_checkpoints, write_dataset
from typer.testing import CliRunner

from torchrl_aops.workflow import operator
from torchrl_aops.workflow.cli import app
from torchrl_aops.workflow.state.store import SelectionStore, read_state

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
HELPERS = str(ROOT / "tests" / "aops_helpers.py")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _select(inputs: Path, out: Path, budget: int, *extra: str) -> list[str]:
    return [
        "select", str(inputs / "ckpt"),
        "--policy-factory", f"{HELPERS}:make_policy",
        "--env", "gymnasium:CartPole-v1",
        "--dataset", str(inputs / "data"),
        "--budget", str(budget), "--out", str(out),
        "--gamma", "0.9", "--num-states", "50", "--max-steps", "25", "--no-progress",
        "--fqe-option", "num_steps=100", "--fqe-option", "hidden_sizes=[16]",
        "--fqe-option", "num_bootstrap=2", "--fqe-option", "min_steps=50",
        *extra,
    ]  # fmt: skip


def _cli(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torchrl_aops.workflow.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """`select --budget 0` on 3 candidates: the state an operator starts from."""
    root = tmp_path_factory.mktemp("refusals")
    write_checkpoints(root / "ckpt", num=3)
    write_dataset(root / "data", frames=300)
    res = CliRunner().invoke(app, _select(root, root / "base", 0))
    assert res.exit_code == 0, res.output
    return root


@pytest.fixture
def out(prepared, tmp_path):
    dest = tmp_path / "out"
    shutil.copytree(prepared / "base", dest)
    return dest


def _candidate(out: Path) -> str:
    return read_state(out / "state.db")["candidates"][0]["id"]


# ----------------------------------------------------------- 1. returns at the door


def test_observe_refuses_what_the_selector_would_refuse_and_the_run_lives_on(out):
    # Failed before the fix: exit 0, the return recorded, then `status` exited 2 for good.
    before = dir_bytes(out)
    res = _cli("observe", str(out), _candidate(out), "1e308", "--unplanned")
    assert res.returncode == 2, res.stderr
    assert "Error: Expected `return` with magnitude at most 1e+100, got 1e+308" in res.stderr
    assert dir_bytes(out) == before
    for value in ("-1e101", "nan", "inf", "12abc"):
        res = invoke_cli("observe", str(out), _candidate(out), value, "--unplanned")
        assert res.returncode == 2, (value, res.stderr)
        assert res.stderr.startswith("Error: Expected `return`"), res.stderr
        assert dir_bytes(out) == before, value
    res = invoke_cli("status", str(out), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["num_rollouts"] == 0


def _poison(out: Path, value: float) -> str:
    """Append a return to the log as torchrl_aops before the fix let `observe` do."""
    con = sqlite3.connect(out / "state.db")
    with con:
        con.execute(
            "INSERT INTO observations (id, candidate, idx, value, seed, timestamp, info) "
            "VALUES ('bad-1', ?, 0, ?, NULL, '2026-01-01T00:00:00+00:00', '{}')",
            (_candidate(out), value),
        )
    con.close()
    return "bad-1"


def test_a_return_that_landed_is_retracted_in_the_log_and_the_run_lives_on(out):
    # Failed before the fix: no `retract` (exit 2, "No such command"), the run was lost.
    oid = _poison(out, 1e308)
    res = invoke_cli("status", str(out))
    assert res.returncode == 2
    assert f"torchrl-aops retract {out} {oid}" in res.stderr, res.stderr
    before = dir_bytes(out)
    res = invoke_cli("retract", str(out), "no-such-id")
    assert res.returncode == 2 and "No observation 'no-such-id'" in res.stderr, res.stderr
    assert dir_bytes(out) == before
    res = _cli("retract", str(out), oid, "--reason", "a typo")
    assert res.returncode == 0, res.stderr
    res = invoke_cli("status", str(out), "--json")
    assert res.returncode == 0, res.stderr
    st = json.loads(res.stdout)
    assert st["num_rollouts"] == 0 and st["retracted"] == [oid]
    # a retraction is a row of the log: the return itself is still there
    with sqlite3.connect(out / "state.db") as con:
        assert con.execute("SELECT value FROM observations").fetchall() == [(1e308,)]
        ((info,),) = con.execute("SELECT info FROM retractions WHERE id = ?", (oid,)).fetchall()
    assert json.loads(info)["reason"] == "a typo"
    assert invoke_cli("retract", str(out), oid).returncode == 0  # a retry is a no-op


def test_after_a_retraction_the_run_is_the_one_that_never_saw_the_return(out, tmp_path):
    twin = tmp_path / "twin"
    shutil.copytree(out, twin)
    a, b = (read_state(out / "state.db")["candidates"][i]["id"] for i in (0, 1))
    operator.observe(out, a, -14170.0, unplanned=True, observation_id="typo")
    operator.observe(out, b, -120.0, unplanned=True, observation_id="good")
    operator.observe(twin, b, -120.0, unplanned=True, observation_id="good")
    operator.retract(out, "typo")
    st, ref = operator.status(out), operator.status(twin)
    assert (st.recommended, st.posterior_mean, st.posterior_std, st.probability_best) == (
        ref.recommended,
        ref.posterior_mean,
        ref.posterior_std,
        ref.probability_best,
    )
    assert st.num_rollouts == ref.num_rollouts == 1 and st.retracted == ("typo",)
    # the id stays taken; the episode is recorded again under another id
    with pytest.raises(ValueError, match="was retracted"):
        operator.observe(out, a, -141.7, unplanned=True, observation_id="typo")
    operator.observe(out, a, -141.7, unplanned=True, observation_id="typo-fixed")
    assert operator.status(out).num_rollouts == 2


# ------------------------------------------------------------- 2, 6, 7. --record-mcap


def test_record_mcap_never_replaces_a_file_unless_overwrite(prepared, out, tmp_path):
    # Failed before the fix: exit 0 and the user's file replaced without a word.
    mine = tmp_path / "existing.mcap"
    mine.write_text("my own notes\n")
    before = dir_bytes(out)
    res = _cli(*_select(prepared, out, 1, "--resume", "--record-mcap", str(mine)))
    assert res.returncode == 2, res.stderr
    assert "--record-mcap" in res.stderr and "--overwrite" in res.stderr, res.stderr
    assert mine.read_text() == "my own notes\n" and dir_bytes(out) == before
    assert res.stdout == ""
    res = invoke_cli(
        *_select(prepared, out, 1, "--resume", "--record-mcap", str(mine), "--overwrite")
    )
    assert res.returncode == 0, res.stderr
    assert mine.read_bytes().startswith(b"\x89MCAP")
    assert len(read_state(out / "state.db")["observations"]) == 1


def test_record_mcap_to_a_directory_is_refused_before_any_work(prepared, out, tmp_path):
    # Failed before the fix: the episodes ran, the report was written, then
    # "[Errno 21] Is a directory" at the very end, leaving DIR.partial.
    target = tmp_path / "recordings"
    target.mkdir()
    before = dir_bytes(out)
    res = _cli(*_select(prepared, out, 1, "--resume", "--record-mcap", str(target)))
    assert res.returncode == 2, res.stderr
    assert "Error: Expected --record-mcap to name a file, got the directory" in res.stderr
    assert dir_bytes(out) == before and not (tmp_path / "recordings.partial").exists()
    assert list(target.iterdir()) == []


def test_record_mcap_under_a_parent_that_cannot_be_made_is_refused(prepared, tmp_path):
    # Failed before the fix: "[Errno 20] Not a directory: ..." naming neither the option
    # nor a fix.
    (tmp_path / "notes.txt").write_text("x")
    out = tmp_path / "out"
    bad = tmp_path / "notes.txt" / "runs" / "rec.mcap"
    res = _cli(*_select(prepared, out, 1, "--record-mcap", str(bad)))
    assert res.returncode == 2, res.stderr
    assert "Cannot write --record-mcap" in res.stderr and "is not a directory" in res.stderr
    assert not out.exists()  # before any work


# ------------------------------------------------------------------- 3. reservations


def test_suggest_n_is_capped_without_a_budget_and_by_the_budget_left(out):
    # Failed before the fix: 100,000 slots reserved (112 s under the lock).
    before = dir_bytes(out)
    t = time.monotonic()
    res = _cli("suggest", str(out), "--n", "100000", timeout=60)
    assert res.returncode == 2, res.stderr
    assert "Expected `n` (--n) at most 1000 slots in one call, got 100000" in res.stderr
    assert dir_bytes(out) == before and time.monotonic() - t < 60
    with SelectionStore(out / "state.db") as store:
        store.update_config(budget=3)
    res = invoke_cli("suggest", str(out), "--n", "4")
    assert res.returncode == 2 and "at most the 3 slot(s) left of the run's budget of 3" in (
        res.stderr
    )
    assert invoke_cli("suggest", str(out), "--n", "3").returncode == 0
    assert invoke_cli("suggest", str(out)).returncode == 2  # the budget is spent by pending slots
    res = invoke_cli("release", str(out), "--all-unreported")
    assert res.returncode == 0 and len(res.stdout.splitlines()) == 3, res.stderr
    assert invoke_cli("suggest", str(out)).returncode == 0  # released slots count no more


def _reserved(out: Path) -> int:
    try:
        with sqlite3.connect(f"{(out / 'state.db').as_uri()}?mode=ro", uri=True) as con:
            return con.execute("SELECT count(*) FROM reservations").fetchone()[0]
    except sqlite3.OperationalError:  # locked by the writer's commit
        return -1


def test_a_killed_suggest_leaves_its_whole_batch_or_nothing(out):
    # Failed before the fix: SIGKILL during `suggest --n` left part of the batch reserved.
    cmd = [sys.executable, "-m", "torchrl_aops.workflow.cli", "suggest", str(out), "--n", "1000"]
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and _reserved(out) <= 0 and time.monotonic() < deadline:
            time.sleep(0.002)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(30)
    while (n := _reserved(out)) < 0:
        time.sleep(0.01)
    assert n in (0, 1000)
    res = invoke_cli("status", str(out), "--json")
    assert res.returncode == 0 and len(json.loads(res.stdout)["pending"]) == n, res.stderr


def test_release_frees_slots_and_status_shows_their_age(out):
    res = invoke_cli("suggest", str(out), "--n", "2", "--json")
    assert res.returncode == 0, res.stderr
    slots = [json.loads(line) for line in res.stdout.splitlines()]
    seeds = [slot["seed"] for slot in slots]
    time.sleep(1.1)
    res = invoke_cli("status", str(out))
    assert res.returncode == 0 and res.stdout.count(" ago (") == 2, res.stdout
    ages = [
        p["age_s"] for p in json.loads(invoke_cli("status", str(out), "--json").stdout)["pending"]
    ]
    assert len(ages) == 2 and all(a >= 1.0 for a in ages)
    before = dir_bytes(out)
    for bad in (["12345"], ["--all-unreported", str(seeds[0])], []):
        res = invoke_cli("release", str(out), *bad)
        assert res.returncode == 2 and res.stderr.startswith("Error: "), (bad, res.stderr)
        assert dir_bytes(out) == before
    res = _cli("release", str(out), str(seeds[0]))
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == [slots[0]["candidate"], str(seeds[0])]
    pending = json.loads(invoke_cli("status", str(out), "--json").stdout)["pending"]
    assert [p["seed"] for p in pending] == [seeds[1]]
    # a released slot's return needs --unplanned
    res = invoke_cli("observe", str(out), slots[0]["candidate"], "-3.0", "--seed", str(seeds[0]))
    assert res.returncode == 2 and "released" in res.stderr, res.stderr
    res = invoke_cli(
        "observe", str(out), slots[0]["candidate"], "-3.0", "--seed", str(seeds[0]), "--unplanned"
    )
    assert res.returncode == 0, res.stderr


# ------------------------------------------------------------ 5. the user's functions


@pytest.mark.parametrize(
    ("option", "function", "message"),
    [
        ("--dataset", "dataset_raising", "RuntimeError: database connection refused"),
        ("--policy-factory", "policy_factory_raising", "RuntimeError: no weights server"),
    ],
)
def test_an_error_inside_a_user_function_is_reported_as_its_own(
    prepared, tmp_path, option, function, message
):
    # Failed before the fix: exit 3, "Internal error ... This is a bug in torchrl-aops".
    args = _select(prepared, tmp_path / "out", 1)
    args[args.index(option) + 1] = f"{HELPERS}:{function}"
    res = _cli(*args)
    assert res.returncode == 2, res.stderr
    assert f"Error: {option} '{HELPERS}:{function}' raised {message}" in res.stderr
    assert "Internal error" not in res.stderr and "Traceback" not in res.stderr
