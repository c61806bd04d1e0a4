"""`torchrl_aops.workflow.pipeline`, the old path of the run: a deprecated alias (0.3)."""

from __future__ import annotations

import importlib

import pytest

from torchrl_aops.selection import posterior
from torchrl_aops.workflow import rundir, settings
from torchrl_aops.workflow.run import front, rewrite, steps

NEW = {
    "LoadedRun": rundir,
    "RunDir": rundir,
    "RunOptions": settings,
    "RunSettings": settings,
    "SelectionResult": steps,
    "SelectionRun": steps,
    "deploy_decision": posterior,
    "load_candidates": front,
    "load_run": rundir,
    "load_selector": front,
    "rewrite_report": rewrite,
    "select_checkpoints": front,
}


def test_every_old_name_is_the_object_at_its_new_place_with_a_warning():
    old = importlib.import_module("torchrl_aops.workflow.pipeline")
    assert sorted(old.__all__) == sorted(NEW)
    for name, module in NEW.items():
        with pytest.warns(DeprecationWarning, match=f"moved to `{module.__name__}`"):
            assert getattr(old, name) is getattr(module, name)
    with pytest.raises(AttributeError, match="has no attribute '_say'"):
        old._say  # noqa: B018


def test_the_0_1_path_still_reaches_the_run():
    with pytest.warns(DeprecationWarning):
        from torchrl_aops.pipeline import select_checkpoints
    assert select_checkpoints is front.select_checkpoints
