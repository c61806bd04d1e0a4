"""Off-policy estimates trained beside the episodes (`ope_wait`): a real child process, the
thread and foreground fallbacks, the estimates joining a run mid-way, and resume."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from aops_helpers import cartpole_cli, cartpole_run, continuous_transitions, write_run_inputs
from torch import nn
from typer.testing import CliRunner

from torchrl_aops.workflow.cli import app
from torchrl_aops.workflow.run._background import BackgroundEstimates, read_progress
from torchrl_aops.workflow.run.front import load_selector, select_checkpoints
from torchrl_aops.workflow.rundir import RunDir
from torchrl_aops.workflow.settings import RunOptions, RunSettings, SettingError
from torchrl_aops.workflow.state.store import SelectionStore, StateCorruptError, read_state

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[3]
FACTORY = "tests/aops_helpers.py:make_policy"
SMALL_FQE = {"num_steps": 60, "hidden_sizes": (8,), "num_bootstrap": 2, "min_steps": 20,
             "lstd_every": 20, "batch_size": 64}  # fmt: skip


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_run_inputs(tmp_path_factory.mktemp("inputs"))


def _select(inputs, out, **kwargs):
    return select_checkpoints(inputs / "ckpt", **{**cartpole_run(inputs, out), **kwargs})


def _report(out):
    return json.loads((out / "report.json").read_text())


def _ope(out):
    return [c["ope"] for c in _report(out)["candidates"]]


def test_ope_wait_is_refused_outside_zero_to_one():
    for bad in (-0.1, 1.5, float("nan"), True, "half"):
        with pytest.raises(SettingError, match="ope_wait"):
            RunOptions(budget=4, ope_wait=bad)
    assert RunOptions(budget=7, ope_wait=0.5).episodes_before_ope == 3
    assert RunOptions(budget=7).episodes_before_ope == 0


def test_estimates_join_after_the_share_of_the_budget(inputs, tmp_path):
    waited = _select(inputs, tmp_path / "wait", budget=6)
    assert "ope_arrival" not in _report(tmp_path / "wait")["metadata"]  # ope_wait=0: today's
    out = tmp_path / "half"
    result = _select(inputs, out, budget=6, ope_wait=0.5)
    meta = _report(out)["metadata"]
    assert meta["ope_wait"] == 0.5
    arrival = meta["ope_arrival"]
    # floor(0.5 * 6) = 3 episodes ran from the fingerprints alone; then the run waited.
    assert arrival["returns_before"] == 3 and arrival["where"] == "process"
    assert arrival["waited_s"] >= 0 and arrival["seconds"] > 0
    # The same estimates as the run that waited (the child writes the same cache).
    assert _ope(out) == pytest.approx(_ope(tmp_path / "wait"), rel=1e-4)
    assert result.num_rollouts == 6
    assert result.selector.observations.num_sources == 1
    # The snapshot saved after the estimates joined restores the run exactly.
    restored, _ = load_selector(out)
    for a, b in zip(restored.posterior(), result.selector.posterior(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert waited.num_rollouts == 6


def test_never_waiting_reports_without_them_and_a_resume_takes_them(inputs, tmp_path):
    out = tmp_path / "out"
    result = _select(inputs, out, budget=4, ope_wait=1.0)
    assert result.num_rollouts == 4
    assert _report(out)["metadata"]["ope_arrival"] is None
    assert _ope(out) == [None] * 4 and result.selector.observations.num_sources == 0
    # Resumed with a larger budget: the estimates train again (the child was stopped) and
    # join before the first new episode with ope_wait=0; no return is lost or doubled.
    more = _select(inputs, out, budget=6, resume=True)
    assert more.num_rollouts == 6 and more.selector.observations.num_sources == 1
    assert all(v is not None for v in _ope(out))
    with SelectionStore(out / "state.db") as store:
        obs = store.observations
    assert len(obs) == 6 and len({o.seed for o in obs}) == 6


def test_cached_estimates_join_where_trained_ones_would(inputs, tmp_path):
    cold = tmp_path / "cold"
    _select(inputs, cold, budget=6, ope_wait=0.5)  # trained in the background
    warm = tmp_path / "warm"
    warm.mkdir()
    (warm / "fqe.json").write_bytes((cold / "fqe.json").read_bytes())
    result = _select(inputs, warm, budget=6, ope_wait=0.5)
    arrival = _report(warm)["metadata"]["ope_arrival"]
    # Held back until the same episode: the rerun over a warm cache chooses the same ones.
    assert arrival["returns_before"] == 3 and arrival["where"] == "cache"
    with SelectionStore(cold / "state.db") as a, SelectionStore(warm / "state.db") as b:
        assert [(o.candidate, o.seed, o.value) for o in a.observations] == [
            (o.candidate, o.seed, o.value) for o in b.observations
        ]
    assert result.selector.observations.num_sources == 1
    # ope_wait=1 never holds them: the warm cache's estimates join before the first episode.
    never = tmp_path / "never"
    never.mkdir()
    (never / "fqe.json").write_bytes((cold / "fqe.json").read_bytes())
    _select(inputs, never, budget=3, ope_wait=1.0)
    arrival = _report(never)["metadata"]["ope_arrival"]
    assert arrival["returns_before"] == 0 and arrival["where"] == "cache"


def test_a_budget_too_small_to_run_an_episode_first_waits_as_before(inputs, tmp_path):
    out = tmp_path / "out"
    _select(inputs, out, budget=6, ope_wait=0.1)  # floor(0.6) = 0: FQE in the foreground
    assert "ope_arrival" not in _report(out)["metadata"]
    assert all(v is not None for v in _ope(out))


def _small_problem(tmp_path):
    data = continuous_transitions()
    settings = RunSettings(env="gymnasium:Pendulum-v1", fqe=SMALL_FQE, gamma=0.9)
    return data, settings, RunDir(tmp_path / "run")


class _Local(nn.Module):  # pickled by reference to this test module
    def __init__(self):
        super().__init__()
        self.net = nn.Linear(3, 1)

    def forward(self, obs):
        return torch.tanh(self.net(obs))


def _policies(cls):
    from tensordict.nn import TensorDictModule

    torch.manual_seed(1)
    return [TensorDictModule(cls(), ["observation"], ["action"]) for _ in range(2)]


def test_a_child_that_fails_is_followed_by_the_foreground(tmp_path):
    from torchrl_aops.errors import DataError

    data, settings, run_dir = _small_problem(tmp_path)
    run_dir.path.mkdir()
    data = data.exclude("is_init")  # no episode starts: FQE refuses the data, here as there
    ids, policies = ["a", "b"], _policies(lambda: nn.Sequential(nn.Linear(3, 1), nn.Tanh()))
    bg = BackgroundEstimates(ids, policies, data, run_dir, settings, cache_tag="t",
                             say=lambda m: None)  # fmt: skip
    assert bg.where == "process"
    timings: dict[str, float] = {}
    with pytest.warns(RuntimeWarning, match="failed in their background process.*initial"):
        with pytest.raises(DataError, match="initial states"):  # the estimator's own error
            bg.result(timings)
    assert bg.where == "foreground" and timings["ope_background_s"] > 0
    bg.close()  # twice is harmless


def test_a_class_a_fresh_interpreter_cannot_import_keeps_the_work_here(tmp_path):
    from torchrl_aops.workflow.run._background import _unimportable

    data, settings, run_dir = _small_problem(tmp_path)
    run_dir.path.mkdir()
    made = type("FromAFile", (_Local,), {"__module__": "_torchrl_aops_factory_mine"})
    main = type("FromMain", (_Local,), {"__module__": "__main__"})
    assert _unimportable(_policies(made)) == "_torchrl_aops_factory_mine.FromAFile"
    assert _unimportable(_policies(main)) == "__main__.FromMain"
    assert _unimportable(_policies(_Local)) is None  # this module: the child's path has it
    notes: list[str] = []
    bg = BackgroundEstimates(["a", "b"], _policies(made), data, run_dir, settings,
                             cache_tag="t", say=notes.append)  # fmt: skip
    assert bg.where == "thread" and "lives in no importable module" in notes[0]
    estimates, _ = bg.result({})  # no child was started, no warning
    assert torch.isfinite(estimates["ope"]).all()


def test_policies_that_do_not_pickle_train_in_a_thread(tmp_path):
    data, settings, run_dir = _small_problem(tmp_path)
    run_dir.path.mkdir()

    class Unpicklable(_Local):  # defined in a function: pickle cannot name it
        pass

    notes: list[str] = []
    ids, policies = ["a", "b"], _policies(Unpicklable)
    bg = BackgroundEstimates(ids, policies, data, run_dir, settings, cache_tag="t",
                             say=notes.append)  # fmt: skip
    assert bg.where == "thread" and "cannot go to a child process" in notes[0]
    estimates, diagnostics = bg.result({})
    assert estimates["ope"].shape == (2,) and torch.isfinite(estimates["ope"]).all()
    assert "fqe_td_error" in diagnostics


def _children(parent_ids: set[int]) -> list[int]:
    """Live processes running the background module (any parent in `parent_ids`, or
    re-parented after its parent died)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if b"torchrl_aops.workflow.run._background" in cmd and state[0] != "Z":
            if int(cmd[cmd.index(b"torchrl_aops.workflow.run._background") + 1]) in parent_ids:
                found.append(int(entry.name))
    return found


@pytest.mark.slow  # a real CLI run killed with SIGKILL while FQE trains, then resumed
@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc; PR_SET_PDEATHSIG is Linux's")
def test_sigkill_while_the_background_estimate_trains_then_resume(inputs, tmp_path):
    out, budget = tmp_path / "out", 30
    slow = str(ROOT / "tests" / "aops_helpers.py") + ":slow_env"
    # FQE long enough (no early stop) to be still training when the parent is killed.
    fqe = ("num_steps=3000", "min_steps=3000", "hidden_sizes=[16]", "num_bootstrap=2")
    args = cartpole_cli(inputs, out, budget, slow, extra=["--ope-wait", "0.5"], fqe=fqe)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "torchrl_aops.workflow.cli", *args],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            try:
                progress = read_progress(out / "ope_progress.json")
                if len(read_state(out / "state.db")["observations"]) >= 3 and progress:
                    break
            except (FileNotFoundError, sqlite3.Error, StateCorruptError):
                pass
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.02)
        assert _children({proc.pid}), "the estimates were not training in a child process"
        assert not (out / "fqe.json").exists()  # nothing had landed yet
        assert progress.startswith("FQE") and progress.endswith("left")
        # An operator's `status` reads the running run (no lock) and says how far FQE is.
        st = CliRunner().invoke(app, ["status", str(out)])
        assert st.exit_code == 0, st.output
        assert "off-policy estimates: FQE" in st.stdout and "left" in st.stdout
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = read_state(out / "state.db")["observations"]
    assert 3 <= len(before) <= budget // 2  # episodes ran before the estimates arrived
    t = time.monotonic()
    while _children({proc.pid}) and time.monotonic() - t < 10:  # the child dies with it
        time.sleep(0.05)
    assert not _children({proc.pid})
    res = CliRunner().invoke(app, [*args, "--resume"])
    assert res.exit_code == 0, res.output
    after = read_state(out / "state.db")["observations"]
    assert len(after) == budget and after[: len(before)] == before
    assert len({o["seed"] for o in after}) == budget
    report = json.loads((out / "report.json").read_text())
    arrival = report["metadata"]["ope_arrival"]
    assert len(before) <= arrival["returns_before"] <= budget // 2
    assert all(c["ope"] is not None for c in report["candidates"])
    assert "the off-policy estimates arrived" in res.stderr


def test_an_env_factory_the_child_cannot_import_stays_with_the_parent(tmp_path):
    data, settings, run_dir = _small_problem(tmp_path)
    run_dir.path.mkdir()
    settings = replace(settings, env=lambda: None)  # a lambda: pickle cannot send it
    ids, policies = ["a", "b"], _policies(lambda: nn.Sequential(nn.Linear(3, 1), nn.Tanh()))
    bg = BackgroundEstimates(ids, policies, data, run_dir, settings, cache_tag="t",
                             say=lambda m: None)  # fmt: skip
    assert bg.where == "process"
    estimates, _ = bg.result({})  # no warning: the child did the work
    assert bg.where == "process" and torch.isfinite(estimates["ope"]).all()


def test_read_progress_says_how_far_and_how_long(tmp_path):
    path = tmp_path / "ope_progress.json"
    assert read_progress(path) is None  # none yet
    state = {"description": "FQE 4/4 policies training", "completed": 250, "total": 1000,
             "started": 1000.0, "updated": 1060.0}  # fmt: skip
    path.write_text(json.dumps(state))
    assert read_progress(path) == "FQE 4/4 policies training: 25%, about 3 min left"
    assert read_progress(path, since=2000.0) is None  # written before this run's background
    path.write_text(json.dumps({**state, "completed": 900}))
    assert read_progress(path).endswith("90%, about 7 s left")
    path.write_text("{not json")
    assert read_progress(path) is None
