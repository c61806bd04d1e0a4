"""Tests for torchrl_aops.workflow.store: atomic, locked, resumable selection state."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from torchrl_aops.workflow.store import (
    Observation,
    SelectionStore,
    StateCorruptError,
    StateLockedError,
)

torch.set_num_threads(1)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class RecordingSelector:
    def __init__(self):
        self.calls = []

    def observe(self, k, value):
        self.calls.append((k, value))


def child_env():
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env["OMP_NUM_THREADS"] = "1"
    return env


def raw_ids(path):
    with open(path, encoding="utf-8") as f:
        return [o["id"] for o in json.load(f)["observations"]]


def test_record_resume_and_replay(tmp_path):
    path = tmp_path / "run" / "state.json"
    with SelectionStore(path, config={"gamma": 0.99, "selector": {"model": "gp"}}) as store:
        assert store.add_candidates(
            [{"id": "a", "path": "ckpt-a", "ope": 1.5, "ope_stderr": 0.1}, {"id": "b"}]
        ) == ["a", "b"]
        store.set_distances([[0.0, 1.0], [1.0, 0.0]])
        o1 = store.record("a", 10.0, seed=0, info={"length": 200})
        o2 = store.record(1, -3.25, seed=1)
        assert isinstance(o1, Observation) and o1.index == 0 and o2.candidate == "b"
    with open(path, encoding="utf-8") as f:
        text = f.read()
    assert '"gamma": 0.99' in text and "\n" in text  # human-readable JSON

    with SelectionStore(path) as store:
        assert [(o.id, o.candidate, o.value, o.seed) for o in store.observations] == [
            (o1.id, "a", 10.0, 0),
            (o2.id, "b", -3.25, 1),
        ]
        assert store.observations[0].info == {"length": 200}
        assert store.config == {"gamma": 0.99, "selector": {"model": "gp"}}
        assert store.candidates[0]["ope"] == 1.5 and store.candidates[1]["ope"] is None
        assert torch.equal(
            store.distances, torch.tensor([[0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
        )
        sel = RecordingSelector()
        assert store.replay(sel) == 2
        assert sel.calls == [(0, 10.0), (1, -3.25)]
        assert store.replay(sel, start=1) == 1
        # new candidates append; old indices do not move; known ids are updated
        assert store.add_candidates([{"id": "c"}, {"id": "a", "status": "missing"}]) == ["c"]
        assert store.candidate_ids == ["a", "b", "c"] and store.candidates[0]["status"] == "missing"


def test_dedupe_by_observation_id(tmp_path):
    path = tmp_path / "state.json"
    with SelectionStore(path) as store:
        store.add_candidates([{"id": "a"}, {"id": "b"}])
        first = store.record("a", 1.0, seed=5, observation_id="ep-0")
        again = store.record("a", 1.0, seed=5, observation_id="ep-0")
        assert again == first and len(store) == 1 and "ep-0" in store
        with pytest.raises(
            ValueError, match="Observation id 'ep-0' is already recorded for candidate 'a'"
        ):
            store.record("b", 1.0, seed=5, observation_id="ep-0")
    assert raw_ids(path) == ["ep-0"]
    # a hand-edited file with a duplicate is read with the first occurrence only
    state = json.loads(path.read_text())
    state["observations"].append(dict(state["observations"][0], value=99.0))
    path.write_text(json.dumps(state))
    with SelectionStore(path) as store:
        assert [(o.id, o.value) for o in store.observations] == [("ep-0", 1.0)]


def test_write_is_atomic_and_fsynced(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    store = SelectionStore(path)
    store.add_candidates([{"id": "a"}])
    store.record("a", 1.0, observation_id="ok")
    before = path.read_bytes()
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))

    def crash(src, dst):
        raise OSError("disk pulled")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk pulled"):
        store.record("a", 2.0, observation_id="lost")
    assert path.read_bytes() == before  # the old state is intact
    assert "lost" not in store and len(store) == 1  # and memory agrees with disk
    assert synced  # the temporary file was fsynced before the rename
    assert list(tmp_path.glob(".state.json.*.tmp")) == []
    monkeypatch.undo()
    store.record("a", 2.0, observation_id="second")
    assert raw_ids(path) == ["ok", "second"]
    store.close()
    # a temporary file left by a killed writer is cleaned up on open
    (tmp_path / ".state.json.abc.tmp").write_text("{partial")
    with SelectionStore(path) as reopened:
        assert len(reopened) == 2
    assert list(tmp_path.glob(".state.json.*.tmp")) == []


def test_lock_contention_from_a_second_process(tmp_path):
    path = tmp_path / "state.json"
    script = textwrap.dedent(
        f"""
        import sys
        from torchrl_aops.workflow.store import SelectionStore, StateLockedError
        try:
            SelectionStore({str(path)!r}).close()
        except StateLockedError as err:
            print("LOCKED", err.pid, err)
            sys.exit(3)
        print("OPENED")
        """
    )
    store = SelectionStore(path)
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=child_env(), timeout=60
    )
    assert out.returncode == 3, out.stderr
    assert f"LOCKED {os.getpid()}" in out.stdout
    assert str(path) in out.stdout and f"locked by process {os.getpid()}" in out.stdout
    # same process, second handle: refused too (flock is per open file)
    with pytest.raises(StateLockedError, match=rf"state\.json is locked by process {os.getpid()}"):
        SelectionStore(path)
    store.close()
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=child_env(), timeout=60
    )
    assert out.returncode == 0 and "OPENED" in out.stdout, out.stderr


CHILD = """
import sys
from torchrl_aops.workflow.store import SelectionStore
path, start, stop = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
store = SelectionStore(path)
store.add_candidates([{"id": f"pi{k}"} for k in range(4)])
for i in range(start, stop):
    store.record(f"pi{i % 4}", float(i) * 0.5, seed=i, observation_id=f"ep-{i}")
    print(f"ep-{i}", flush=True)
store.close()
print("DONE", flush=True)
"""


def test_sigkill_mid_run_loses_nothing_and_counts_nothing_twice(tmp_path):
    path = tmp_path / "state.json"
    child = tmp_path / "child.py"
    child.write_text(CHILD)
    proc = subprocess.Popen(
        [sys.executable, str(child), str(path), "0", "100000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=child_env(),
    )
    printed = []
    deadline = time.monotonic() + 60
    while len(printed) < 40 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        printed.append(line.strip())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert len(printed) == 40, proc.stderr.read()
    printed += [line.strip() for line in proc.stdout.read().splitlines()]  # lines still in the pipe

    ids = raw_ids(path)  # the file is whole JSON: no torn write
    assert len(ids) == len(set(ids))
    assert set(printed) <= set(ids)
    assert ids == [f"ep-{i}" for i in range(len(ids))]  # in order, none lost in between
    assert len(ids) - len(printed) <= 1  # at most the episode whose write had not returned

    # resume: the restarted worker retries from a checkpointed counter that lags behind
    n_before = len(ids)
    restart = max(0, len(printed) - 10)
    out = subprocess.run(
        [sys.executable, str(child), str(path), str(restart), str(n_before + 20)],
        capture_output=True,
        text=True,
        env=child_env(),
        timeout=60,
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("DONE"), out.stderr
    with SelectionStore(path) as store:
        obs = store.observations
        assert [o.id for o in obs] == [f"ep-{i}" for i in range(n_before + 20)]
        assert all(o.value == int(o.id[3:]) * 0.5 and o.seed == int(o.id[3:]) for o in obs)
        sel = RecordingSelector()
        store.replay(sel)
        assert len(sel.calls) == n_before + 20


def test_seeds_and_errors(tmp_path):
    path = tmp_path / "state.json"
    with SelectionStore(path) as store:
        assert store.reserve_seeds(3) == [0, 1, 2]
        store.add_candidates([{"id": "a"}])
        store.record("a", 1.0)
        with pytest.raises(
            ValueError, match="Expected `value` to be finite, got nan for candidate 'a'"
        ):
            store.record("a", float("nan"))
        with pytest.raises(KeyError, match="Unknown candidate 'zz'"):
            store.record("zz", 1.0)
        with pytest.raises(IndexError, match=r"Expected `candidate` index in \[0, 1\), got 4"):
            store.record(4, 1.0)
        with pytest.raises(TypeError, match="Expected `seed` to be an int or None, got float"):
            store.record("a", 1.0, seed=1.5)
        with pytest.raises(ValueError, match=r"Expected `distances` of shape \(1, 1\)"):
            store.set_distances([[0.0, 1.0]])
        with pytest.raises(ValueError, match="non-empty string 'id'"):
            store.add_candidates([{"path": "x"}])
        with pytest.raises(ValueError, match="Expected `n` to be a positive integer"):
            store.reserve_seeds(0)
    with SelectionStore(path) as store:
        assert store.reserve_seeds() == [3]  # seeds are never handed out twice
    store.close()
    with pytest.raises(ValueError, match="is closed"):
        store.record("a", 1.0)

    bad = tmp_path / "bad.json"
    bad.write_text("{torn")
    with pytest.raises(StateCorruptError, match="is not valid JSON"):
        SelectionStore(bad)
    bad.write_text(json.dumps({"format": "other"}))
    with pytest.raises(
        StateCorruptError, match="Expected .* format 'torchrl_aops.selection_state'"
    ):
        SelectionStore(bad)
    # a failed open releases the lock
    bad.write_text("{torn")
    with pytest.raises(StateCorruptError):
        SelectionStore(bad)


def test_real_selector_replay(tmp_path):
    selector = pytest.importorskip("torchrl_aops.selection.selector")
    d = torch.tensor([[0.0, 0.3, 1.0], [0.3, 0.0, 0.8], [1.0, 0.8, 0.0]], dtype=torch.float64)
    path = tmp_path / "state.json"
    with SelectionStore(path) as store:
        store.add_candidates(
            [{"id": n, "ope": v} for n, v in zip("abc", (1.0, 2.0, 0.5), strict=True)]
        )
        store.set_distances(d)
        live = selector.ActivePolicySelector(d, ope=[1.0, 2.0, 0.5], names=list("abc"), seed=0)
        for seed, value in zip(store.reserve_seeds(4), (1.5, 2.5, 0.0, 2.0), strict=True):
            k = live.suggest()
            store.record(k, value, seed=seed)
            live.observe(k, value)
    with SelectionStore(path) as store:
        ope = [c["ope"] for c in store.candidates]
        replayed = selector.ActivePolicySelector(
            store.distances, ope=ope, names=store.candidate_ids
        )
        assert store.replay(replayed) == 4
        assert replayed.history == live.history
