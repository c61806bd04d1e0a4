"""`torchrl_aops.workflow.store`, the old path of the state store: a deprecated alias (0.3)."""

from __future__ import annotations

import importlib
import warnings

import pytest
import torch

from torchrl_aops.workflow.state import store as new


def test_every_old_name_is_the_object_at_its_new_place_with_a_warning():
    old = importlib.import_module("torchrl_aops.workflow.store")
    assert set(old.__all__) == set(new.__all__)
    for name in old.__all__:
        with pytest.warns(DeprecationWarning, match=f"`torchrl_aops.workflow.store.{name}` moved"):
            assert getattr(old, name) is getattr(new, name)
    assert sorted(dir(old)) == sorted(old.__all__)
    with pytest.raises(AttributeError, match="has no attribute 'replay'"):
        old.replay  # noqa: B018


def test_importing_the_old_path_warns_nothing_until_a_name_is_read():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        importlib.reload(importlib.import_module("torchrl_aops.workflow.store"))


def test_the_stores_replay_is_deprecated_and_replays_as_before(tmp_path):
    from torchrl_aops import ActivePolicySelector

    with new.SelectionStore(tmp_path / "state.db") as store:
        store.add_candidates([{"id": "a"}, {"id": "b"}])
        store.record("b", 2.0, seed=0)
        store.record("a", 1.0, seed=1)
        sel = ActivePolicySelector(torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
        with pytest.warns(DeprecationWarning, match="`SelectionStore.replay` is deprecated"):
            assert store.replay(sel, start=1) == 1
    assert sel.history == [(0, 1.0)]
