"""The selector snapshot `OUT/selector.pt`: plain data, never unpickled."""

from __future__ import annotations

import pytest
import torch
from conftest import random_problem

from torchrl_aops import ActivePolicySelector, GPPriors, SelectorConfig
from torchrl_aops.workflow.run import _restore
from torchrl_aops.workflow.rundir import SNAPSHOT_FILE
from torchrl_aops.workflow.state import _snapshot


def test_a_snapshot_is_read_with_weights_only(tmp_path, monkeypatch):
    d, ope, _ = random_problem(4, 0)
    sel = ActivePolicySelector(d, ope=ope[0], priors=GPPriors(bias=(0.2, 2.0)))
    sel.observe(1, 3.0)
    torch.save({"observations": 0, "last_observation_id": None, "state_dict": sel.state_dict()},
               tmp_path / SNAPSHOT_FILE)  # fmt: skip
    calls = []
    real_load = torch.load

    def load(*args, **kwargs):
        calls.append(kwargs.get("weights_only"))
        return real_load(*args, **kwargs)

    monkeypatch.setattr(torch, "load", load)

    class EmptyStore:
        observations = []
        retractions = ()

    snap = _snapshot.read_snapshot(tmp_path / SNAPSHOT_FILE, EmptyStore())
    assert calls == [True]
    assert snap is not None and snap["state_dict"]["priors"]["bias"] == [0.2, 2.0]


def test_an_old_pickled_snapshot_is_never_unpickled(tmp_path):
    """torchrl_aops < 0.2 pickled the GPPriors object: ignored, the run rebuilds from its log."""
    torch.save({"observations": 0, "state_dict": {"priors": GPPriors()}},
               tmp_path / SNAPSHOT_FILE)  # fmt: skip

    class EmptyStore:
        observations = []
        retractions = ()

    with pytest.warns(RuntimeWarning, match="selector.pt is not plain data"):
        assert _snapshot.read_snapshot(tmp_path / SNAPSHOT_FILE, EmptyStore()) is None


def _prepared_store(path):
    from torchrl_aops.workflow.state.store import SelectionStore

    store = SelectionStore(path, config={"seed": 0})
    store.add_candidates([{"id": f"c{i}"} for i in range(4)])  # no OPE: uniform suggestions
    d, _, _ = random_problem(4, 0)
    store.set_distances(d)
    return store


def test_open_selector_replays_the_suggestions_of_select_slots_after_the_snapshot(tmp_path):
    # A `select` killed between reserving a slot and recording its return: the resumed
    # selector's random stream must be where the killed one's was (failed before the fix:
    # the stream was the snapshot's, one suggestion behind, so the next pick could differ).
    with _prepared_store(tmp_path / "state.db") as store:
        sel = _restore.open_selector(tmp_path / SNAPSHOT_FILE, store, SelectorConfig())
        _snapshot.save_snapshot(tmp_path / SNAPSHOT_FILE, store, sel)
        for pending in ([], [1]):
            k = sel.suggest(pending=pending)
            store.reserve(k, info={"source": "select", "pending": pending})
        store.reserve(2, info={"source": "operator"})  # an operator's slot: not replayed
        expected = sel.state_dict()["rng"]
    with _prepared_store(tmp_path / "state.db") as store:
        resumed = _restore.open_selector(tmp_path / SNAPSHOT_FILE, store, SelectorConfig())
        assert torch.equal(resumed.state_dict()["rng"], expected)
        assert [resumed.suggest() for _ in range(5)] == [sel.suggest() for _ in range(5)]
        # once saved, the snapshot reflects those slots: nothing is replayed twice
        _snapshot.save_snapshot(tmp_path / SNAPSHOT_FILE, store, resumed)
        again = _restore.open_selector(tmp_path / SNAPSHOT_FILE, store, SelectorConfig())
        assert torch.equal(again.state_dict()["rng"], resumed.state_dict()["rng"])


def test_the_snapshot_holds_no_distances_and_restores_with_the_stores(tmp_path):
    from torchrl_aops.workflow.state.store import SelectionStore

    k = 30
    d, ope, _ = random_problem(k, 2)
    store = SelectionStore(tmp_path / "state.db")
    store.add_candidates({"id": f"c{i}", "ope": float(ope[0, i])} for i in range(k))
    store.set_distances(d)
    sel = _restore.open_selector(tmp_path / SNAPSHOT_FILE, store, SelectorConfig())
    for i in range(4):
        p = sel.suggest()
        store.record(f"c{p}", float(i), seed=i, observation_id=f"episode-{i}")
        sel.observe(p, float(i))
        _snapshot.save_snapshot(tmp_path / SNAPSHOT_FILE, store, sel)
    snap = torch.load(tmp_path / SNAPSHOT_FILE, weights_only=True)
    assert snap["state_dict"]["distances"] is None
    assert max(t.numel() for t in snap["state_dict"]["model"].values()) < k * k
    again = _restore.open_selector(tmp_path / SNAPSHOT_FILE, store, SelectorConfig())
    assert again.history == sel.history
    assert [again.suggest() for _ in range(1)] == [sel.suggest()]
    torch.testing.assert_close(again.posterior()[0], sel.posterior()[0], rtol=0, atol=0)


def test_a_kill_between_a_logged_return_and_its_snapshot_resumes_exactly(tmp_path):
    # `select` logs a return, then writes the snapshot; killed in between, the resumed
    # selector must make the last suggestion before replaying that return, as the killed one
    # did (failed before: it replayed the return first, so the lazy GP refit started from
    # other hyper-parameters and the posterior differed in its last bits).
    from torchrl_aops.workflow.state.store import SelectionStore

    k = 12
    d, ope, _ = random_problem(k, 3)
    with SelectionStore(tmp_path / "state.db", config={"seed": 0}) as store:
        store.add_candidates({"id": f"c{i}", "ope": float(ope[0, i])} for i in range(k))
        store.set_distances(d)
        sel = _restore.open_selector(tmp_path / SNAPSHOT_FILE, store, SelectorConfig())
        _snapshot.save_snapshot(tmp_path / SNAPSHOT_FILE, store, sel)
        for step in range(6):
            p = sel.suggest(pending=[])
            r = store.reserve(p, info={"source": "select", "pending": [], "observed": len(store)})
            value = float(ope[0, p]) + 0.3 * step
            store.record(f"c{p}", value, seed=r["seed"], observation_id=f"episode-{r['seed']}")
            sel.observe(p, value)
            if step < 5:  # the last snapshot is never written: the kill
                _snapshot.save_snapshot(tmp_path / SNAPSHOT_FILE, store, sel)
            sel.recommend()  # as `select` does after each return (the lazy refit)
    with SelectionStore(tmp_path / "state.db") as store:
        resumed = _restore.open_selector(tmp_path / SNAPSHOT_FILE, store, SelectorConfig())
    torch.testing.assert_close(resumed.posterior()[0], sel.posterior()[0], rtol=0, atol=0)
    torch.testing.assert_close(resumed.posterior()[1], sel.posterior()[1], rtol=0, atol=0)
    assert [resumed.suggest() for _ in range(3)] == [sel.suggest() for _ in range(3)]
