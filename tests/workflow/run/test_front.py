"""`select_checkpoints`, the run in one call: its refusals; `load_candidates`, `load_selector`."""

from __future__ import annotations

import pytest
import torch
from aops_helpers import (
    cartpole_run,
    write_run_inputs,
)

from torchrl_aops.workflow.run.front import load_candidates, load_selector, select_checkpoints

torch.set_num_threads(1)
FACTORY = "tests/aops_helpers.py:make_policy"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_run_inputs(tmp_path_factory.mktemp("inputs"))


def _select(inputs, out, **kwargs):
    args = cartpole_run(inputs, out, policy_factory=FACTORY)
    args.update(kwargs)
    return select_checkpoints(inputs / "ckpt", **args)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"budget": -1}, "`budget`"),
        ({"workers": 0}, "`workers`"),
        ({"stop_when_confident": 1.5}, "`stop_when_confident`"),
        ({"env": "atari:Pong"}, "Expected `env` to be an env name"),
    ],
)
def test_bad_arguments(inputs, tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        _select(inputs, tmp_path / "out", **kwargs)


def test_empty_directory(inputs, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="Found no usable checkpoint"):
        select_checkpoints(
            tmp_path / "empty",
            policy_factory=FACTORY,
            env="gymnasium:CartPole-v1",
            dataset=inputs / "data",
            budget=1,
            out_dir=tmp_path / "out",
        )


def test_load_candidates_scans_as_a_run_does_and_names_what_it_skips(inputs, tmp_path):
    cands, skipped = load_candidates(inputs / "ckpt", FACTORY)
    assert len(cands.present) == 4
    assert len(skipped) == 1 and "checkpoint-000000099999" in skipped[0]
    with pytest.raises(ValueError, match="Expected `checkpoint_dir` .* to be a directory"):
        load_candidates(tmp_path / "missing", FACTORY)


def test_load_selector_reads_back_the_run(inputs, tmp_path):
    result = _select(inputs, tmp_path / "out", budget=2)
    selector, records = load_selector(tmp_path / "out")
    assert [r["id"] for r in records] == [c.id for c in result.candidates] == selector.names
    assert len(selector.history) == 2
