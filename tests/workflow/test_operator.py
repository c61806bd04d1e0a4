"""Operator in the loop (ask / tell): the Python API, and real subprocesses with a SIGKILL."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from aops_helpers import write_checkpoints, write_dataset
from typer.testing import CliRunner

from torchrl_aops.workflow import operator
from torchrl_aops.workflow.cli import app
from torchrl_aops.workflow.state.store import SelectionStore, StateLockedError, read_state

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
FACTORY = str(ROOT / "tests" / "aops_helpers.py") + ":make_policy"
FQE_OPTS = [
    *("--fqe-option", "num_steps=100"),
    *("--fqe-option", "hidden_sizes=[16]"),
    *("--fqe-option", "num_bootstrap=2"),
    *("--fqe-option", "min_steps=50"),
]


def _select(inputs, out, budget, *extra):
    return [
        "select",
        str(inputs / "ckpt"),
        *("--policy-factory", FACTORY),
        *("--env", "gymnasium:CartPole-v1"),
        *("--dataset", str(inputs / "data")),
        *("--budget", str(budget)),
        *("--out", str(out)),
        *("--gamma", "0.9"),
        *("--num-states", "50"),
        *("--max-steps", "25"),
        "--no-progress",
        *FQE_OPTS,
        *extra,
    ]


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """`select --budget 0`: candidates, FQE, fingerprints and state; no episode."""
    root = tmp_path_factory.mktemp("operator")
    write_checkpoints(root / "ckpt", num=3)
    write_dataset(root / "data", frames=300)
    res = CliRunner().invoke(app, _select(root, root / "base", 0))
    assert res.exit_code == 0, res.output
    with SelectionStore(root / "base" / "state.db") as store:
        assert len(store) == 0 and store.distances is not None
    return root


@pytest.fixture
def out(prepared, tmp_path):
    import shutil

    dest = tmp_path / "out"
    shutil.copytree(prepared / "base", dest)
    return dest


def _state(out: Path) -> dict:
    """The whole recorded state, comparable with `==` (distances as lists)."""
    state = read_state(out / "state.db")
    d = state.pop("distances")
    return {**state, "distances": None if d is None else d.tolist()}


def fake_return(candidate: str, seed: int) -> float:
    """The return measured 'on the robot': negative, and different per candidate and seed."""
    return -100.0 - 10.0 * (hash(candidate) % 7) - 0.1 * seed


# ------------------------------------------------------------------ Python API


def test_suggest_reserves_distinct_slots(out):
    a = operator.suggest(out, 2)
    b = operator.suggest(out, 1)
    seeds = [s.seed for s in a + b]
    assert len(set(seeds)) == 3
    assert all(Path(s.checkpoint).is_dir() for s in a + b)
    st = operator.status(out)
    assert len(st.pending) == 3 and st.num_rollouts == 0 and st.budget == 0


def test_observe_is_idempotent_and_refusals_change_nothing(out):
    (slot,) = operator.suggest(out)
    before = _state(out)
    bad = [
        (dict(candidate="nope", value=1.0, seed=slot.seed), "Unknown candidate 'nope'"),
        (dict(candidate=slot.candidate, value=math.nan, seed=slot.seed), "finite, got nan"),
        (dict(candidate=slot.candidate, value=math.inf, seed=slot.seed), "finite, got inf"),
        (dict(candidate=slot.candidate, value=1.0, seed=slot.seed + 99), "was not reserved"),
        (dict(candidate=slot.candidate, value=1.0), "Expected `--seed`"),
    ]
    for kwargs, match in bad:
        with pytest.raises(ValueError, match=match):
            operator.observe(out, **kwargs)
    assert _state(out) == before
    o1 = operator.observe(out, slot.candidate, -141.7, seed=slot.seed)
    o2 = operator.observe(out, slot.candidate, -141.7, seed=slot.seed)  # retry
    assert o1.id == o2.id == slot.observation_id
    with pytest.raises(ValueError, match="already recorded"):
        operator.observe(out, slot.candidate, -1.0, seed=slot.seed)
    st = operator.status(out)
    assert st.num_rollouts == 1 and st.pending == () and st.rollouts[slot.candidate] == 1
    # What the stop reads: within the default tolerance, or one asked for (0: the best).
    assert st.probability_good >= st.probability_best and st.tolerance >= 0
    exact = operator.status(out, tolerance=0.0)
    assert exact.tolerance == 0.0 and exact.probability_good == exact.probability_best
    assert operator.status(out, tolerance=1e9).probability_good == 1.0
    with pytest.raises(ValueError, match="`tolerance` to be a finite number >= 0"):
        operator.status(out, tolerance=-1.0)
    # an episode nobody reserved needs --unplanned; the checkpoint path names the candidate too
    other = next(c for c in st.rollouts if c != slot.candidate)
    with pytest.raises(ValueError, match="reserved for candidate"):
        operator.observe(out, other, 3.0, seed=slot.seed, observation_id="x")
    path = next(r["path"] for r in _state(out)["candidates"] if r["id"] == other)
    obs = operator.observe(out, path, 3.0, unplanned=True, observation_id="bench-1")
    assert obs.candidate == other and operator.status(out).num_rollouts == 2


def test_select_resume_respects_slots_that_operators_hold(prepared, out):
    # Failed before the fix: `select` ignored the operator's pending slot, ran the whole
    # budget itself and the operator's return then made the log one longer than the budget.
    (slot,) = operator.suggest(out)
    res = CliRunner().invoke(app, _select(prepared, out, 3, "--resume"))
    assert res.exit_code == 0, res.output
    assert "1 episode(s) reserved by operators are still pending" in res.stderr
    obs = _state(out)["observations"]
    assert len(obs) == 2 and slot.seed not in {o["seed"] for o in obs}
    assert [p["seed"] for p in operator.status(out).pending] == [slot.seed]
    with SelectionStore(out / "state.db") as store:
        own = [r for r in store.reservations if r["info"]["source"] == "select"]
    assert len(own) == 2 and all(slot.index in r["info"]["pending"] for r in own)
    # the operator reports; the budget is then full and a resume runs nothing more
    operator.observe(out, slot.candidate, -1.0, seed=slot.seed)
    res = CliRunner().invoke(app, _select(prepared, out, 3, "--resume"))
    assert res.exit_code == 0, res.output
    obs = _state(out)["observations"]
    assert len(obs) == 3 and len({o["seed"] for o in obs}) == 3
    assert operator.status(out).pending == ()


def test_lock_is_waited_for_then_refused(out):
    with SelectionStore(out / "state.db"):
        t = time.perf_counter()
        with pytest.raises(StateLockedError):
            operator.suggest(out, timeout=0.3)
        assert time.perf_counter() - t >= 0.3


def test_status_reads_a_run_another_process_holds(out):
    before = operator.status(out)
    with SelectionStore(out / "state.db"):  # a `select` writing it holds the lock
        t = time.perf_counter()
        held = operator.status(out, timeout=0.3)
        assert time.perf_counter() - t < 30  # never waited for the lock
    assert held.to_dict() | {"pending": []} == before.to_dict() | {"pending": []}
    assert held.ope_progress is None  # the run's estimates are in


def test_unprepared_directory(tmp_path):
    with pytest.raises(ValueError, match="--budget 0"):
        operator.suggest(tmp_path)


# ------------------------------------------------------------ real processes


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "torchrl_aops.workflow.cli", *args]


ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(_cli(*args), capture_output=True, text=True, env=ENV, timeout=120)


@pytest.mark.slow
@pytest.mark.serial  # the kill waits a fixed time for the process to reach the lock
def test_ask_tell_processes_two_operators_sigkill_then_resume(prepared, out):
    recorded: dict[str, float] = {}
    # 1. one operator's loop of suggest / observe processes (negative returns as positionals)
    for _ in range(2):
        res = _run("suggest", str(out), "--json")
        assert res.returncode == 0, res.stderr
        slot = json.loads(res.stdout.splitlines()[0])
        assert {"candidate", "checkpoint", "seed"} <= set(slot)
        value = fake_return(slot["candidate"], slot["seed"])
        res = _run("observe", str(out), slot["candidate"], f"{value}", "--seed", str(slot["seed"]))
        assert res.returncode == 0, res.stderr
        recorded[f"episode-{slot['seed']}"] = value

    # 2. two operators at once: distinct slots, both returns recorded
    procs = [
        subprocess.Popen(
            _cli("suggest", str(out), "--json"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
        )
        for _ in range(2)
    ]
    slots = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 0, stderr
        slots.append(json.loads(stdout))
    assert slots[0]["seed"] != slots[1]["seed"]
    procs = []
    for slot in slots:
        value = fake_return(slot["candidate"], slot["seed"])
        recorded[f"episode-{slot['seed']}"] = value
        args = ["observe", str(out), slot["candidate"], str(value), "--seed", str(slot["seed"])]
        procs.append(subprocess.Popen(_cli(*args), stderr=subprocess.PIPE, text=True, env=ENV))
    for p in procs:
        assert p.wait(timeout=120) == 0, p.stderr.read()
        p.stderr.close()

    # 3. a killed observe: SIGKILL while it waits for the lock; nothing is recorded
    slot = operator.suggest(out)[0].to_dict()
    value = fake_return(slot["candidate"], slot["seed"])
    args = ["observe", str(out), slot["candidate"], str(value), "--seed", str(slot["seed"])]
    with SelectionStore(out / "state.db"):
        proc = subprocess.Popen(_cli(*args), env=ENV, stderr=subprocess.DEVNULL)
        time.sleep(3.0)  # imported and polling the lock
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert len(_state(out)["observations"]) == 4
    # the operator retries (a process, then in-process): counted once
    assert _run(*args).returncode == 0
    assert CliRunner().invoke(app, args).exit_code == 0
    recorded[f"episode-{slot['seed']}"] = value
    # refusals: one clear line, exit code 2, nothing changed
    before = _state(out)
    for bad in (
        ["nope", "1.0", "--seed", "0"],
        [slot["candidate"], "nan", "--seed", "0"],
        [slot["candidate"], "-1.5", "--seed", "999"],
    ):
        res = CliRunner().invoke(app, ["observe", str(out), *bad])
        assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1, res.output
    assert _state(out) == before

    res = CliRunner().invoke(app, ["status", str(out), "--json"])
    st = json.loads(res.stdout)
    assert st["num_rollouts"] == 5 and st["pending"] == []
    assert 0.0 <= st["probability_best"] <= 1.0 and st["expected_regret"] >= 0.0
    assert st["probability_good"] >= st["probability_best"] and st["tolerance"] >= 0.0
    res = CliRunner().invoke(app, ["status", str(out), "--tolerance", "0"])
    assert res.exit_code == 0 and "P(within 0 of the best)" in res.stdout, res.output
    res = CliRunner().invoke(app, ["status", str(out), "--tolerance", "-1"])
    assert res.exit_code == 2 and "--tolerance to be a finite number >= 0" in res.stderr

    # 4. `select --resume` finishes the budget: every return counted once
    res = CliRunner().invoke(app, _select(prepared, out, 8, "--resume"))
    assert res.exit_code == 0, res.output
    obs = _state(out)["observations"]
    assert len(obs) == 8 and len({o["id"] for o in obs}) == 8
    by_id = {o["id"]: o["value"] for o in obs}
    assert all(by_id[k] == v for k, v in recorded.items())
    assert len({o["seed"] for o in obs}) == 8
    # the budget is spent: operators get no slot beyond it (issue 26)
    with pytest.raises(ValueError, match=r"at most the 0 slot\(s\) left of the run's budget of 8"):
        operator.suggest(out)
