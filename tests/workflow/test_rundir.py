"""RunDir: the one owner of a run's output directory and its paths."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from aops_helpers import FAST_FQE, write_checkpoints, write_dataset

from torchrl_aops.workflow import operator
from torchrl_aops.workflow.run.steps import SelectionRun
from torchrl_aops.workflow.rundir import RunDir, load_run
from torchrl_aops.workflow.state.store import StateLockedError

torch.set_num_threads(1)
FACTORY = f"{Path(__file__).parents[1] / 'aops_helpers.py'}:make_policy"


def test_the_path_is_expanded_and_made_absolute_once(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    assert RunDir("~/runs/a").path == tmp_path / "home" / "runs" / "a"
    assert RunDir("rel").path == tmp_path / "rel"
    run = RunDir("rel")
    assert RunDir(run) == run and os.fspath(run) == str(tmp_path / "rel")
    assert run.state_file.parent == run.report_file.parent == run.snapshot_file.parent == run.path
    with pytest.raises(TypeError, match="Expected the output directory to be a path, got int"):
        RunDir(3)


def test_check_writable_refuses_a_file_and_says_whether_it_created(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        RunDir(tmp_path / "file" / "out").check_writable()
    run = RunDir(tmp_path / "new")
    assert run.check_writable() is True and run.check_writable() is False
    run.remove_if_empty()
    assert not run.path.exists()


def test_no_state_and_a_held_lock(tmp_path):
    run = RunDir(tmp_path)
    with pytest.raises(ValueError, match="run `select` first"):
        load_run(tmp_path)
    with run.open_store():
        with pytest.raises(StateLockedError):
            run.open_store(timeout=0.1)


def test_checkpoint_paths_and_candidate_names(tmp_path):
    run = RunDir(tmp_path)
    with run.open_store() as store:
        store.add_candidates(
            [{"id": "a", "path": "ck/a"}, {"id": "b", "path": "ck/b"}, {"id": "c"}]
        )
        store.update_config(checkpoint_dir="/data/ckpts")
        a, _, c = store.candidates
        assert run.checkpoint_path(store, a) == "/data/ckpts/ck/a"
        assert run.checkpoint_path(store, c) is None
        assert run.candidate_id(store, "ck/b/") == "b"
        assert run.candidate_id(store, "/data/ckpts/ck/a") == "a"
        assert run.candidate_id(store, "nope") == "nope"
        with pytest.raises(ValueError, match="has no distances yet"):
            run.selector(store)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("inputs")
    write_checkpoints(root / "ckpt", num=3)
    write_dataset(root / "data", frames=200)
    return root


def test_a_home_relative_checkpoint_dir_is_stored_and_handed_out_expanded(
    inputs, tmp_path, monkeypatch
):
    # Failed before RunDir: `Path("~/ckpts").absolute()` stored `<cwd>/~/ckpts`, and
    # `suggest` handed that path to the operator.
    home = tmp_path / "home"
    home.mkdir()
    (home / "ckpts").symlink_to(inputs / "ckpt", target_is_directory=True)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(tmp_path)
    with SelectionRun(
        "~/ckpts",
        policy_factory=FACTORY,
        env="gymnasium:CartPole-v1",
        dataset=inputs / "data",
        out_dir="~/out",
        budget=0,
        gamma=0.9,
        num_states=20,
        max_steps=10,
        fqe=FAST_FQE,
        progress=False,
    ) as run:
        run.prepare().offline().online()
        result = run.finish()
    assert result.recommended_path.parent == home / "ckpts"
    assert load_run(home / "out").config["checkpoint_dir"] == str(home / "ckpts")
    (slot,) = operator.suggest(home / "out")
    assert slot.checkpoint.startswith(str(home / "ckpts") + os.sep)
    assert os.path.isdir(slot.checkpoint)
