"""Tests for torchrl_aops.workflow.state.store: durable, locked, resumable selection state.

The store returns what was observed; a selector sees it through the run's replay
(`workflow/run/_replay.py`), used here as a run uses it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import pytest
import torch

from torchrl_aops.workflow.run._replay import replay
from torchrl_aops.workflow.state.store import (
    Observation,
    SelectionStore,
    StateCorruptError,
    StateLockedError,
    read_state,
)

torch.set_num_threads(1)

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")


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
    return [o["id"] for o in read_state(path)["observations"]]


def test_record_resume_and_replay(tmp_path):
    path = tmp_path / "run" / "state.db"
    with SelectionStore(path, config={"gamma": 0.99, "selector": {"model": "gp"}}) as store:
        assert store.add_candidates(
            [{"id": "a", "path": "ckpt-a", "ope": 1.5, "ope_stderr": 0.1}, {"id": "b"}]
        ) == ["a", "b"]
        store.set_distances([[0.0, 1.0], [1.0, 0.0]])
        o1 = store.record("a", 10.0, seed=0, info={"length": 200})
        o2 = store.record(1, -3.25, seed=1)
        assert isinstance(o1, Observation) and o1.index == 0 and o2.candidate == "b"
    # a closed state is one self-contained file plus its distances, readable without the store
    files = sorted(p.name for p in path.parent.iterdir() if not p.name.endswith(".lock"))
    assert len(files) == 2 and files[0] == "state.db", files
    assert re.fullmatch(r"state\.db\.distances\.[0-9a-f]{16}\.npy", files[1]), files
    raw = read_state(path)
    assert raw["config"] == {"gamma": 0.99, "selector": {"model": "gp"}}
    assert [o["value"] for o in raw["observations"]] == [10.0, -3.25]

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
        assert replay(store, sel) == 2
        assert sel.calls == [(0, 10.0), (1, -3.25)]
        assert replay(store, sel, start=1) == 1
        # new candidates append; old indices do not move; known ids are updated
        assert store.add_candidates([{"id": "c"}, {"id": "a", "status": "missing"}]) == ["c"]
        assert store.candidate_ids == ["a", "b", "c"] and store.candidates[0]["status"] == "missing"


def test_dedupe_by_observation_id(tmp_path):
    path = tmp_path / "state.db"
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
    # the database itself refuses a second row with one id
    with sqlite3.connect(path) as conn, pytest.raises(sqlite3.IntegrityError, match="UNIQUE"):
        conn.execute(
            "INSERT INTO observations (id, candidate, idx, value, seed, timestamp, info) "
            "VALUES ('ep-0', 'a', 0, 99.0, 5, 'now', '{}')"
        )
    # a hand-edited version-1 JSON file with a duplicate is migrated with the first only
    legacy = tmp_path / "old.json"
    state = json.loads(open(os.path.join(DATA, "state_v1.json"), encoding="utf-8").read())
    state["observations"].append(dict(state["observations"][0], value=99.0))
    legacy.write_text(json.dumps(state))
    with SelectionStore(legacy) as store:
        assert [o.value for o in store.observations] == [10.0, 21.5, 3.25]


def test_write_is_durable_and_a_failed_write_changes_nothing(tmp_path):
    path = tmp_path / "state.db"
    store = SelectionStore(path)
    store.add_candidates([{"id": "a"}])
    store.record("a", 1.0, observation_id="ok")
    # every commit is fsynced through the write-ahead log
    assert store._conn.execute("PRAGMA journal_mode").fetchone() == ("wal",)
    assert store._conn.execute("PRAGMA synchronous").fetchone() == (2,)  # FULL
    # a full disk: SQLite refuses to grow the file past its current size
    pages = store._conn.execute("PRAGMA page_count").fetchone()[0]
    store._conn.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(sqlite3.OperationalError, match="full"):
        for i in range(10_000):  # until the page in use is full
            store.record("a", 2.0, observation_id=f"fill-{i}", info={"pad": "x" * 500})
    n = len(store)
    assert raw_ids(path) == [o.id for o in store.observations]  # memory agrees with disk
    with pytest.raises(sqlite3.OperationalError, match="full"):
        store.update_config(big="y" * 100_000)
    assert "big" not in store.config and "big" not in read_state(path)["config"]
    store._conn.execute("PRAGMA max_page_count = 1073741823")
    store.record("a", 2.0, observation_id="second")
    assert raw_ids(path)[n:] == ["second"] and len(store) == n + 1
    store.close()
    # a temporary file left by a killed writer is cleaned up on open
    (tmp_path / ".state.db.abc.tmp").write_text("{partial")
    (tmp_path / "state.db.distances.0123456789abcdef.npy").write_bytes(b"orphan")
    with SelectionStore(path) as reopened:
        assert len(reopened) == n + 1
    assert list(tmp_path.glob(".state.db.*.tmp")) == []
    assert list(tmp_path.glob("state.db.distances.*")) == []  # not referenced: removed


def test_records_never_rewrite_the_distances_or_the_log(tmp_path):
    """What one record writes does not grow with K or with the log (the O(1) property)."""
    path = tmp_path / "state.db"
    k = 300
    with SelectionStore(path) as store:
        store.add_candidates([{"id": f"pi{i}", "ope": float(i)} for i in range(k)])
        d = torch.rand(k, k, dtype=torch.float64)
        store.set_distances(d)
        (dist_file,) = tmp_path.glob("state.db.distances.*.npy")
        before = dist_file.stat()
        wal = tmp_path / "state.db-wal"
        sizes = []
        for i in range(400):
            start = wal.stat().st_size
            store.reserve_seeds(1)
            store.record(i % k, float(i), seed=i, observation_id=f"ep-{i}")
            sizes.append(wal.stat().st_size - start)
        after = dist_file.stat()
        assert (after.st_mtime_ns, after.st_ino) == (before.st_mtime_ns, before.st_ino)
        # the log grows by whole pages per commit (or restarts at a checkpoint), never by a
        # rewrite of the state: no commit appends more than a few pages
        page = store._conn.execute("PRAGMA page_size").fetchone()[0]
        assert max(sizes) <= 8 * (page + 24), max(sizes)
        assert torch.equal(store.distances, d)
    with SelectionStore(path) as store:
        assert torch.equal(store.distances, d) and len(store) == 400
    # a distances file changed behind the store's back is refused, not silently used
    dist_file.write_bytes(dist_file.read_bytes()[:-8] + b"\x00" * 8)
    with SelectionStore(path) as store, pytest.raises(StateCorruptError, match="other content"):
        _ = store.distances


def test_migrates_a_version_1_json_state(tmp_path):
    """A state.json written by torchrl_aops 0.1 (tests/workflow/data/state_v1.json)."""
    src = os.path.join(DATA, "state_v1.json")
    legacy = json.loads(open(src, encoding="utf-8").read())

    def check(store):
        assert store.candidate_ids == ["step-100", "step-200", "step-300"]
        assert [c["ope"] for c in store.candidates] == [12.5, 20.0, None]
        assert torch.equal(store.distances, torch.tensor(legacy["distances"], dtype=torch.float64))
        assert [(o.id, o.index, o.value, o.seed, o.info["length"]) for o in store.observations] == [
            ("episode-0", 0, 10.0, 0, 100),
            ("episode-1", 1, 21.5, 1, 101),
            ("episode-2", 2, 3.25, 2, 102),
        ]
        assert [o.timestamp for o in store.observations] == [
            o["timestamp"] for o in legacy["observations"]
        ]
        assert store.config == {"gamma": 0.99, "seed": 0, "selector_kwargs": {}}
        assert store.reserve_seeds(1) == [4]  # the reserved but unrecorded seed 3 stays used

    # 1. in place: the JSON path becomes the database, the JSON is kept next to it
    in_place = tmp_path / "a" / "state.json"
    in_place.parent.mkdir()
    shutil.copy(src, in_place)
    assert read_state(in_place)["observations"][2]["value"] == 3.25  # readable before
    with SelectionStore(in_place) as store:
        check(store)
    assert json.loads((tmp_path / "a" / "state.json.v1.bak").read_text()) == legacy
    with SelectionStore(in_place) as store:
        assert len(store) == 3 and store.reserve_seeds(1) == [5]
    # 2. into a new database; the JSON is renamed so that nothing resumes from it
    old = tmp_path / "b" / "state.json"
    old.parent.mkdir()
    shutil.copy(src, old)
    with SelectionStore(tmp_path / "b" / "state.db", migrate_from=old) as store:
        check(store)
    assert not old.exists() and (tmp_path / "b" / "state.json.migrated").is_file()
    # a migration refused by the old file's lock changes nothing
    shutil.copy(src, tmp_path / "c.json")
    holder = SelectionStore(tmp_path / "c.json")  # migrates c.json in place, holds its lock
    try:
        with pytest.raises(StateLockedError, match=r"c\.json is locked"):
            SelectionStore(tmp_path / "c.db", migrate_from=tmp_path / "c.json")
        assert not (tmp_path / "c.db").exists()
    finally:
        holder.close()


def test_lock_contention_from_a_second_process(tmp_path):
    path = tmp_path / "state.db"
    script = textwrap.dedent(
        f"""
        import sys
        from torchrl_aops.workflow.state.store import SelectionStore, StateLockedError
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
    with pytest.raises(StateLockedError, match=rf"state\.db is locked by process {os.getpid()}"):
        SelectionStore(path)
    store.close()
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=child_env(), timeout=60
    )
    assert out.returncode == 0 and "OPENED" in out.stdout, out.stderr


CHILD = """
import sys
from torchrl_aops.workflow.state.store import SelectionStore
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
    path = tmp_path / "state.db"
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

    ids = raw_ids(path)  # read without the store, log left by the killed writer included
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
        replay(store, sel)
        assert len(sel.calls) == n_before + 20


def test_seeds_and_errors(tmp_path):
    path = tmp_path / "state.db"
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
    with pytest.raises(StateCorruptError, match="neither a SQLite selection state nor valid JSON"):
        SelectionStore(bad)
    bad.write_text(json.dumps({"format": "other"}))
    with pytest.raises(
        StateCorruptError, match="Expected .* format 'torchrl_aops.selection_state'"
    ):
        SelectionStore(bad)
    other = tmp_path / "other.db"
    sqlite3.connect(other).execute("CREATE TABLE t (x)").connection.close()
    with pytest.raises(StateCorruptError, match="without a readable selection state"):
        SelectionStore(other)
    # a failed open releases the lock
    bad.write_text("{torn")
    with pytest.raises(StateCorruptError):
        SelectionStore(bad)


def test_real_selector_replay(tmp_path):
    selector = pytest.importorskip("torchrl_aops.selection.selector")
    d = torch.tensor([[0.0, 0.3, 1.0], [0.3, 0.0, 0.8], [1.0, 0.8, 0.0]], dtype=torch.float64)
    path = tmp_path / "state.db"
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
        assert replay(store, replayed) == 4
        assert replayed.history == live.history


def test_import_works_without_fcntl_and_the_store_says_why(tmp_path):
    # Failed before the fix: `import torchrl_aops` raised ImportError where fcntl is missing.
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['fcntl'] = None\n"
        "import torchrl_aops, torchrl_aops.workflow.run.steps\n"
        "from torchrl_aops.workflow.state.store import SelectionStore\n"
        "try:\n"
        f"    SelectionStore({str(tmp_path / 'state.json')!r})\n"
        "except RuntimeError as err:\n"
        "    print('REFUSED', err)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "REFUSED" in res.stdout and "fcntl.flock" in res.stdout


def test_state_files_get_the_permissions_of_the_umask(tmp_path):
    # Failed before the atomic writer's fix: state.json was created 0600 whatever the umask.
    import os
    import stat

    from torchrl_aops.workflow.state.store import SelectionStore

    old = os.umask(0o022)
    try:
        with SelectionStore(tmp_path / "state.json") as store:
            store.add_candidates([{"id": "a"}])
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "state.json").stat().st_mode) == 0o644


def test_record_refuses_what_a_selector_would_refuse_and_nothing_is_written(tmp_path):
    # Failed before the fix: 1e200 was logged (the run loop's selector refused it only after),
    # and every later replay of the log failed.
    path = tmp_path / "state.db"
    with SelectionStore(path) as store:
        store.add_candidates([{"id": "a"}, {"id": "b"}])
        store.record("a", -1.0, observation_id="ok")
    before = path.read_bytes()
    with SelectionStore(path) as store:
        for bad in (1e200, -1e101, float("inf"), torch.tensor([1.0, 2.0]), "3.0"):
            with pytest.raises((ValueError, TypeError), match="`value`"):
                store.record("b", bad)
        assert len(store) == 1
    assert path.read_bytes() == before


def test_retractions_are_rows_of_the_log_and_replays_skip_them(tmp_path):
    path = tmp_path / "state.db"
    with SelectionStore(path) as store:
        store.add_candidates([{"id": "a"}, {"id": "b"}])
        for i, v in enumerate([1.0, 2.0, 3.0]):
            store.record("ab"[i % 2], v, seed=i, observation_id=f"ep-{i}")
        assert store.retract("ep-1", info={"reason": "typo"}).value == 2.0
        assert store.retract("ep-1").value == 2.0  # a retry
        with pytest.raises(KeyError, match="No observation 'ep-9'"):
            store.retract("ep-9")
        with pytest.raises(ValueError, match="was retracted"):
            store.record("b", 2.0, seed=1, observation_id="ep-1")
    with SelectionStore(path) as store:  # read back
        assert [o.id for o in store.observations] == ["ep-0", "ep-2"]
        assert len(store) == 2 and store.num_logged == 3 and "ep-1" in store
        assert [r["id"] for r in store.retractions] == ["ep-1"]
        assert store.retractions[0]["info"] == {"reason": "typo"}
        sel = RecordingSelector()
        replay(store, sel)
        assert sel.calls == [(0, 1.0), (0, 3.0)]
    state = read_state(path)
    assert [o["id"] for o in state["observations"]] == ["ep-0", "ep-2"]
    assert [r["id"] for r in state["retractions"]] == ["ep-1"]


def test_reserve_many_is_one_transaction_and_release_frees_slots(tmp_path):
    path = tmp_path / "state.db"
    with SelectionStore(path) as store:
        store.add_candidates([{"id": "a"}, {"id": "b"}])
        with pytest.raises(KeyError, match="Unknown candidate 'zz'"):
            store.reserve_many(["a", "zz"])  # checked whole before any is written
        assert store.num_reserved == 0 and store.reservations == ()
        recs = store.reserve_many(["a", "b", 1])
        assert [(r["candidate"], r["seed"]) for r in recs] == [("a", 0), ("b", 1), ("b", 2)]
        store.record("a", 1.0, seed=0)
        with pytest.raises(ValueError, match="Slot 0 already has a recorded return"):
            store.release([1, 0])
        with pytest.raises(KeyError, match="Slot 7 was never reserved"):
            store.release([7])
        assert [r["seed"] for r in store.pending_reservations()] == [1, 2]
        assert "released" in store.release([1])[0]
    with SelectionStore(path) as store:
        assert [r["seed"] for r in store.pending_reservations()] == [2]
        assert store.num_reserved == 3


def test_an_ope_value_a_selector_would_refuse_is_refused_by_the_store(tmp_path):
    with SelectionStore(tmp_path / "state.db") as store:
        with pytest.raises(ValueError, match="magnitude at most 1e"):
            store.add_candidates([{"id": "a", "ope": 1e200}])
        store.add_candidates([{"id": "a", "ope": 1.0}])
        with pytest.raises(ValueError, match="magnitude at most 1e"):
            store.set_ope("a", 1.0, stderr=-1e150)
        assert store.candidates[0]["ope"] == 1.0 and store.candidate_ids == ["a"]


def test_trace_entries_persist_once_per_return(tmp_path):
    path = tmp_path / "state.db"
    with SelectionStore(path) as store:
        store.add_candidates([{"id": "a"}, {"id": "b"}])
        store.record("a", 1.0, seed=0, observation_id="ep-0")
        first = store.add_trace("ep-0", {"step": 1, "posterior_mean": 1.0})
        assert first == {"step": 1, "posterior_mean": 1.0, "observation_id": "ep-0"}
        # A retry after a crash keeps the first entry.
        assert store.add_trace("ep-0", {"step": 1, "posterior_mean": 2.0}) == first
        with pytest.raises(KeyError, match="No observation 'ep-9'"):
            store.add_trace("ep-9", {"step": 2})
        assert store.traced("ep-0") and not store.traced("ep-9")
        live = read_state(path)["trace"]  # read while the store is open
    assert live == [first]
    with SelectionStore(path) as store:
        assert store.trace == (first,)
