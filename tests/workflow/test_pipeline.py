"""select_checkpoints end to end on CartPole: caches, batch mode, early stop, resume."""

from __future__ import annotations

import json

import pytest
import torch
from aops_helpers import FAST_FQE, write_checkpoints, write_corrupt_checkpoint, write_dataset

from torchrl_aops import fqe as fqe_module
from torchrl_aops.workflow.pipeline import load_selector, select_checkpoints
from torchrl_aops.workflow.store import SelectionStore

torch.set_num_threads(1)
FACTORY = "tests/aops_helpers.py:make_policy"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("inputs")
    write_checkpoints(root / "ckpt", num=4)
    write_corrupt_checkpoint(root / "ckpt")
    write_dataset(root / "data", frames=300)
    return root


def _common(inputs, out):
    return dict(
        policy_factory=FACTORY,
        env="gymnasium:CartPole-v1",
        dataset=inputs / "data",
        budget=6,
        out_dir=out,
        gamma=0.9,
        num_states=50,
        progress=False,
        fqe_kwargs=FAST_FQE,
        max_steps=25,
    )


def _select(inputs, out, **kwargs):
    args = _common(inputs, out)
    args.update(kwargs)
    return select_checkpoints(inputs / "ckpt", **args)


def test_select_end_to_end_then_resume_reuses_caches(inputs, tmp_path, monkeypatch):
    out = tmp_path / "out"
    result = _select(inputs, out)
    assert len(result.candidates) == 4 and result.num_rollouts == 6
    assert len(result.skipped) == 1 and "checkpoint-000000099999" in result.skipped[0]
    assert result.recommended_path.is_dir()
    assert result.recommended == result.candidates[result.recommended_index].id
    report = json.loads((out / "report.json").read_text())
    assert report["num_candidates"] == 4 and report["num_rollouts"] == 6
    assert sum(c["num_rollouts"] for c in report["candidates"]) == 6
    assert all(c["ope"] is not None for c in report["candidates"])
    assert report["metadata"]["skipped"] == list(result.skipped)
    assert (out / "report.png").stat().st_size > 0
    # The selector rebuilt from the snapshot matches the live one exactly.
    restored, _ = load_selector(out)
    for a, b in zip(restored.posterior(), result.selector.posterior(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)

    # A resumed run with a larger budget recomputes neither FQE nor fingerprints.
    def boom(*args, **kwargs):
        raise AssertionError("FQE refitted despite the cache")

    monkeypatch.setattr(fqe_module.FQE, "fit", boom)
    more = _select(inputs, out, budget=9, resume=True)
    assert more.num_rollouts == 9
    with SelectionStore(out / "state.db") as store:
        obs = store.observations
    assert len(obs) == 9 and len({o.id for o in obs}) == 9 and len({o.seed for o in obs}) == 9


def test_batch_mode_with_two_workers(inputs, tmp_path):
    result = _select(inputs, tmp_path / "out", budget=5, workers=2)
    assert result.num_rollouts == 5
    with SelectionStore(tmp_path / "out" / "state.db") as store:
        assert len({o.seed for o in store.observations}) == 5


def test_stop_when_confident(inputs, tmp_path):
    result = _select(inputs, tmp_path / "out", budget=20, stop_when_confident=0.01)
    assert result.stopped_early and result.num_rollouts == 1
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["metadata"]["stopped_early"] is True and report["num_rollouts"] == 1


def test_refuses_to_overwrite_or_change_settings(inputs, tmp_path):
    out = tmp_path / "out"
    _select(inputs, out, budget=1)
    with pytest.raises(ValueError, match="already holds a selection run; pass resume=True"):
        _select(inputs, out, budget=1)
    with pytest.raises(ValueError, match="Expected `gamma` of the resumed run to be 0.9"):
        _select(inputs, out, budget=1, gamma=0.5, resume=True)
    with pytest.raises(ValueError, match="Expected `env` of the resumed run to be 'gymnasium:Cart"):
        _select(inputs, out, budget=1, env="gymnasium:Acrobot-v1", resume=True)
    with pytest.raises(ValueError, match="Expected `selector_kwargs` of the resumed run"):
        _select(inputs, out, budget=1, selector_kwargs={"sqrt_beta": 3.0}, resume=True)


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


def test_resume_adds_new_checkpoints_as_candidates(inputs, tmp_path):
    import shutil

    from aops_helpers import make_policy
    from torchrl.checkpoint import Checkpoint

    ckpt = tmp_path / "ckpt"
    shutil.copytree(inputs / "ckpt", ckpt)
    out = tmp_path / "out"
    first = select_checkpoints(ckpt, **{**_common(inputs, out), "budget": 4})
    torch.manual_seed(7)
    Checkpoint(policy=make_policy()).save(ckpt / "checkpoint-000000000500")
    second = select_checkpoints(ckpt, **{**_common(inputs, out), "budget": 8, "resume": True})
    assert len(first.candidates) == 4 and len(second.candidates) == 5
    assert second.candidates[:4] == first.candidates
    assert second.selector.names[:4] == first.selector.names
    assert second.selector.history[:4] == first.selector.history
    report = json.loads((out / "report.json").read_text())
    assert report["num_candidates"] == 5 and report["num_rollouts"] == 8
    assert report["candidates"][4]["ope"] is not None
    restored, _ = load_selector(out)
    torch.testing.assert_close(restored.posterior()[0], second.selector.posterior()[0])
