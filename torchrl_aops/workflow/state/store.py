"""Selection state that survives crashes: a SQLite log, one row per change.

Online episodes are the expensive part of A-OPS, so not one return may be lost
or counted twice when a run is killed. :class:`SelectionStore` keeps the
selection state in one SQLite database (stdlib :mod:`sqlite3`, write-ahead log
mode, `synchronous=FULL`):

- the candidates (ids, paths, OPE values and their standard errors), one row each,
- the configuration (hyper-parameters, selector keyword arguments),
- the observation log: every episodic return with its candidate, episode
  seed, UTC timestamp and a unique observation id (`INSERT OR IGNORE` on the id),
- the episode-seed counter,
- the trace: after a return, what `select` reported of the posterior (the
  recommendation, its posterior, P(best), expected regret, the budget used), one
  row per return (:meth:`SelectionStore.add_trace`).

The selector's own snapshot is a separate file (`selector.pt`, see
:mod:`torchrl_aops.workflow.rundir`).

The `(K, K)` policy distances live in their own file next to it
(`<file>.distances.npy`, written once per candidate set, checked by its
SHA-256 on reading). Every mutating call is one committed transaction, fsynced
before it returns, whose cost does not grow with the number of candidates or
of logged returns: recording the 10,000th return at K=1000 costs what the
first did (`benchmarks/store_write.py`). The observation log is the source of
truth: the store returns what was observed (:attr:`SelectionStore.observations`) and
never calls into a selector; whoever builds one replays them
(:meth:`torchrl_aops.workflow.rundir.RunDir.selector`). An observation id recorded
twice (a worker retrying after a crash) is stored once.

A JSON state file written by torchrl_aops 0.1 (format version 1) is migrated
on opening: pass it as `path` (it is converted in place, the JSON kept as
`<file>.v1.bak`) or as `migrate_from` of a new database (it is renamed
`<file>.migrated`). :func:`read_state` reads either kind without taking the
lock, e.g. to inspect a running selection.

One process at a time owns a state: the store holds an exclusive
`fcntl.flock` on `<file>.lock` for its whole life and a second process gets a
:class:`StateLockedError` naming the file and the PID holding it. The kernel
drops the lock when the holder dies, even by `SIGKILL`.

The parts live beside this module, in `workflow/state/`: the lock (`_lock.py`), the
database (`_db.py`), the value codec (`_codec.py`), the distances file
(`_distances.py`), the 0.1 reader and its migration (`_legacy.py`), the slots
(`_reservations.py`) and the observation log with its trace (`_log.py`), with what these
two use of the store declared for the type checker (`_parts.py`).

Network file systems: keep the state on a disk local to the process that
writes it. `flock` is advisory and, on NFS, either emulated with POSIX locks
or local to one client, and SQLite's write-ahead log needs shared memory that
all its users map on one host; neither the lock nor the log's durability holds
for two machines writing one file over NFS, SMB or a FUSE mount. In a cluster
run only the driver writes the state (workers return results to it), so the
output directory belongs on the driver's local disk.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import (
    ArgumentError,
    ArgumentTypeError,
    ClosedError,
    MissingFileError,
    NotFoundError,
    OutOfRangeError,
    StateCorruptError,
    StateLockedError,
)
from ._codec import decode, dumps, encode, float64_tensor, optional_float, utc_now
from ._db import (
    connect,
    damaged,
    initialise,
    is_sqlite,
    read_connection,
    read_db,
    reservation_rows,
    wal,
)
from ._distances import load_distances, write_distances
from ._legacy import migrate, read_legacy
from ._lock import flock, unlock
from ._log import ObservationLog
from ._records import Observation
from ._reservations import Reservations

if TYPE_CHECKING:
    import torch

# torch is imported where tensors are made (distances, tensors in a config), not here: the
# operator's `observe`, `retract` and `release` read and write the log without it.

__all__ = [
    "LEGACY_STATE_FILE",
    "STATE_FILE",
    "Observation",
    "SelectionStore",
    "StateCorruptError",
    "StateLockedError",
    "has_run_state",
    "open_run_store",
    "read_state",
]

STATE_FILE = "state.db"  # the state of a run, inside its output directory
LEGACY_STATE_FILE = "state.json"  # torchrl_aops 0.1; migrated to STATE_FILE when opened


def read_state(path: str | os.PathLike) -> dict[str, Any]:
    """Read a selection state without taking its lock (e.g. while a run writes it).

    Args:
        path: a state database, or a JSON state of format version 1.

    Returns:
        A dict with `"config"`, `"candidates"`, `"next_seed"` (JSON-compatible,
        tensors encoded as by the store), `"observations"`
        (a list of :class:`Observation` dicts, in log order, without the
        retracted ones), `"retractions"` (`{"id", "timestamp", "info"}` of
        each retracted observation), `"trace"` (:attr:`SelectionStore.trace`) and
        `"distances"` (a `(K, K)` float64 tensor, or `None`).

    Raises:
        FileNotFoundError: `path` does not exist.
        StateCorruptError: it is not a selection state.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     with SelectionStore(f"{d}/state.db") as store:
        ...         _ = store.add_candidates([{"id": "a"}])
        ...         _ = store.record("a", 1.0, seed=0, observation_id="ep-0")
        ...         live = read_state(f"{d}/state.db")  # while the store is open
        ...     [o["id"] for o in live["observations"]]
        ['ep-0']
    """
    path = Path(path).expanduser().absolute()
    if not path.is_file():
        raise MissingFileError(f"Expected a selection state at {str(path)!r}; there is none.")
    if not is_sqlite(path):
        state = read_legacy(path)
        d = state.get("distances")
        state["distances"] = None if d is None else float64_tensor(d)
        state.setdefault("trace", [])
        return state
    try:
        conn = read_connection(path)
        try:
            state = read_db(conn, path)
        finally:
            conn.close()
    except sqlite3.DatabaseError as err:
        raise damaged(path, err) from err
    gone = {r["id"] for r in state["retractions"]}
    state["observations"] = [o.to_dict() for o in state["observations"] if o.id not in gone]
    state["distances"] = load_distances(path, state.pop("distances_file", None))
    return state


class SelectionStore(Reservations, ObservationLog):
    """Crash-safe, single-owner storage of a selection run.

    Opening the store takes the lock; close it (or use it as a context
    manager) to release it. Every mutating method has committed the change
    to disk when it returns; a call that raises changes nothing.

    Args:
        path: the state database (e.g. `out/state.db`); created (with its
            directory) if missing. A JSON state of version 1 at this path is
            migrated in place (the JSON is kept as `<path>.v1.bak`).

    Keyword Args:
        config: configuration to record in a new state; for an existing one
            it is merged over the stored configuration.
        migrate_from: a JSON state of version 1 to import when `path` does
            not exist yet; it is renamed `<migrate_from>.migrated` afterwards
            so that no later run resumes from it.

    Raises:
        StateLockedError: another process holds the state (or `migrate_from`).
        StateCorruptError: the file is not a selection state.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     with SelectionStore(f"{d}/state.db", config={"gamma": 0.99}) as store:
        ...         _ = store.add_candidates([{"id": "a", "ope": 1.0}, {"id": "b"}])
        ...         obs = store.record("b", 12.5, seed=3, observation_id="ep-1")
        ...         again = store.record("b", 12.5, seed=3, observation_id="ep-1")  # retry
        ...     with SelectionStore(f"{d}/state.db") as store:
        ...         [(o.candidate, o.value, o.seed) for o in store.observations]
        [('b', 12.5, 3)]
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        config: Mapping[str, Any] | None = None,
        migrate_from: str | os.PathLike | None = None,
    ) -> None:
        self.path = Path(path).expanduser().absolute()
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._mutex = threading.RLock()
        self._lock_fd: int | None = None
        self._conn: sqlite3.Connection | None = None
        self._in_wal = False
        self._distances: torch.Tensor | None = None
        self._frozen_reservations: list[dict[str, Any]] | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock_fd = flock(self.lock_path, self.path)
        try:
            self._remove_stale_temporaries()
            created = False
            if self.path.exists() and not is_sqlite(self.path):
                migrate(self.path, read_legacy(self.path), source=None)
            elif (
                not self.path.exists() and migrate_from is not None and Path(migrate_from).exists()
            ):
                source = Path(migrate_from).expanduser().absolute()
                fd = flock(source.with_name(source.name + ".lock"), source)
                try:
                    migrate(self.path, read_legacy(source), source=source)
                finally:
                    unlock(fd)
            else:
                created = not self.path.exists()
            self._conn = connect(self.path, create=created)
            # A state left in WAL mode (a writer killed before closing) is folded back on close.
            (mode,) = self._conn.execute("PRAGMA journal_mode").fetchone()
            self._in_wal = str(mode).lower() == "wal"
            if created:
                initialise(self._conn, {"created_at": utc_now()})
            self._load()
            if config is not None:
                self.update_config(**dict(config))
        except sqlite3.DatabaseError as err:
            self.close()
            raise damaged(self.path, err) from err
        except BaseException:
            self.close()
            raise

    @classmethod
    def read_only(cls, path: str | os.PathLike) -> SelectionStore:
        """The state as it is now, read without its lock (a run may be writing it).

        The store comes back closed: every reading method and property works (on
        what was committed when it was read), every write raises
        :class:`~torchrl_aops.errors.ClosedError`, and no file is changed (the
        write-ahead log a live writer keeps is read, not folded). `report` reads a
        run this way, finished or not.

        Raises:
            MissingFileError: there is no state at `path`.
            StateCorruptError: the file is not a readable selection state, or a state
                of torchrl_aops 0.1 (`select --resume` migrates it).
        """
        self = cls.__new__(cls)
        self.path = Path(path).expanduser().absolute()
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._mutex = threading.RLock()
        self._lock_fd, self._conn, self._in_wal, self._distances = None, None, False, None
        self._frozen_reservations = None
        if not self.path.is_file():
            raise MissingFileError(
                f"Expected a selection state at {str(self.path)!r}; there is none.",
                path=self.path,
            )
        if not is_sqlite(self.path):
            raise StateCorruptError(
                f"{self.path} is a selection state of torchrl_aops 0.1; `select --resume` "
                "migrates it, then it can be read.",
                path=self.path,
            )
        try:
            conn = read_connection(self.path)
            try:
                self._load(conn, cleanup=False)
                self._frozen_reservations = [json.loads(r) for (r,) in reservation_rows(conn)]
            finally:
                conn.close()
        except sqlite3.DatabaseError as err:
            raise damaged(self.path, err) from err
        return self

    def close(self) -> None:
        """Release the lock; the store cannot be used afterwards."""
        with self._mutex:
            if self._conn is not None:
                try:
                    # Fold the write-ahead log into the file: a closed state is one
                    # self-contained file that can be copied or read anywhere.
                    if self._in_wal:
                        self._conn.execute("PRAGMA journal_mode=DELETE")
                except sqlite3.Error:
                    pass  # a reader holds the file; the log stays next to it
                finally:
                    self._conn.close()
                    self._conn = None
            if self._lock_fd is not None:
                try:
                    unlock(self._lock_fd)
                finally:
                    self._lock_fd = None

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._lock_fd is None

    def __enter__(self) -> SelectionStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def _check_open(self) -> sqlite3.Connection:
        if self._lock_fd is None or self._conn is None:
            raise ClosedError(f"The store for {self.path} is closed; open a new SelectionStore.")
        return self._conn

    # -------------------------------------------------------------------- I/O

    def _remove_stale_temporaries(self) -> None:
        # Left by a writer killed between creating and renaming its temporary file.
        for stale in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            stale.unlink(missing_ok=True)

    def _load(self, conn: sqlite3.Connection | None = None, *, cleanup: bool = True) -> None:
        state = read_db(self._check_open() if conn is None else conn, self.path)
        self._config: dict[str, Any] = state.get("config", {})
        self._next_seed = int(state.get("next_seed", 0))
        self._distances_file: dict[str, Any] | None = state.get("distances_file")
        self._candidates: list[dict[str, Any]] = state["candidates"]
        self._observations: list[Observation] = state["observations"]  # the whole log
        self._retracted: dict[str, dict[str, Any]] = {r["id"]: r for r in state["retractions"]}
        self._trace: list[dict[str, Any]] = state["trace"]
        self._traced = {str(t["observation_id"]) for t in self._trace}
        self._live: list[Observation] = [
            o for o in self._observations if o.id not in self._retracted
        ]
        self._cand_index = {c["id"]: i for i, c in enumerate(self._candidates)}
        self._obs_index = {o.id: i for i, o in enumerate(self._observations)}
        if not cleanup:
            return
        # Distance files of earlier candidate sets, or of a writer killed before its commit.
        current = None if self._distances_file is None else self._distances_file["file"]
        for old in self.path.parent.glob(f"{self.path.name}.distances.*.npy"):
            if old.name != current:
                old.unlink(missing_ok=True)

    def _commit(self, statements: Sequence[tuple[str, Sequence[Any]]]) -> sqlite3.Cursor | None:
        """Run `statements` in one transaction, durable on return; the last cursor (or None)."""
        conn = self._check_open()
        if not self._in_wal:
            self._in_wal = wal(conn)
        conn.execute("BEGIN IMMEDIATE")
        try:
            cursor = None
            for sql, params in statements:
                cursor = conn.execute(sql, params)
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        return cursor

    def _set_meta(self, key: str, value: Any) -> tuple[str, Sequence[Any]]:
        return "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, dumps(value))

    # ------------------------------------------------------------ candidates

    @property
    def candidates(self) -> tuple[dict[str, Any], ...]:
        """Candidate records in index order (copies)."""
        return tuple(dict(c) for c in self._candidates)

    @property
    def candidate_ids(self) -> list[str]:
        """Candidate ids in index order."""
        return [c["id"] for c in self._candidates]

    def index(self, candidate: int | str) -> int:
        """Index of a candidate given its id or index."""
        n = len(self._candidates)
        if isinstance(candidate, str):
            if candidate not in self._cand_index:
                raise NotFoundError(
                    f"Unknown candidate {candidate!r}; the store has {n} candidates. "
                    "Add it with `add_candidates` first."
                )
            return self._cand_index[candidate]
        if isinstance(candidate, bool) or not isinstance(candidate, (int, np.integer)):
            raise ArgumentTypeError(
                f"Expected `candidate` to be an id or an index, got {type(candidate).__name__}."
            )
        if not 0 <= candidate < n:
            raise OutOfRangeError(f"Expected `candidate` index in [0, {n}), got {candidate}.")
        return int(candidate)

    def add_candidates(self, records: Iterable[Mapping[str, Any] | Any]) -> list[str]:
        """Add candidates, or update the fields of known ones; never removes any.

        Args:
            records: mappings with at least `"id"` (and optionally `"path"`,
                `"ope"`, `"ope_stderr"`, `"status"`, ...), or objects with a
                `to_dict()` method such as `checkpoints.Candidate`.

        Returns:
            The ids that were new, in the order they were added.
        """
        with self._mutex:
            self._check_open()
            changed: dict[str, dict[str, Any]] = {}  # id -> full new record
            added: list[str] = []
            for record in records:
                rec = dict(record.to_dict() if hasattr(record, "to_dict") else record)
                cid = rec.get("id")
                if not isinstance(cid, str) or not cid:
                    raise ArgumentError(
                        "Expected every candidate record to have a non-empty string 'id', got "
                        f"{cid!r}."
                    )
                for key in ("ope", "ope_stderr"):
                    if key in rec:
                        rec[key] = optional_float(rec[key], f"{key} of candidate {cid!r}")
                rec = encode(rec)
                if cid in changed:
                    changed[cid].update(rec)
                elif cid in self._cand_index:
                    changed[cid] = {**self._candidates[self._cand_index[cid]], **rec}
                else:
                    changed[cid] = {"ope": None, "ope_stderr": None, **rec}
                    added.append(cid)
            new_index = {cid: len(self._candidates) + i for i, cid in enumerate(added)}
            self._commit(
                [
                    (
                        "INSERT OR REPLACE INTO candidates (idx, id, record) VALUES (?, ?, ?)",
                        (self._cand_index.get(cid, new_index.get(cid)), cid, dumps(rec)),
                    )
                    for cid, rec in changed.items()
                ]
            )
            for cid, rec in changed.items():
                if cid in self._cand_index:
                    self._candidates[self._cand_index[cid]] = rec
            for cid in added:
                self._cand_index[cid] = len(self._candidates)
                self._candidates.append(changed[cid])
            return added

    def set_ope(
        self, candidate: int | str, value: float | None, stderr: float | None = None
    ) -> None:
        """Record the off-policy estimate of a candidate and its standard error."""
        with self._mutex:
            self._check_open()
            idx = self.index(candidate)
            rec = {
                **self._candidates[idx],
                "ope": optional_float(value, "value"),
                "ope_stderr": optional_float(stderr, "stderr"),
            }
            self._commit([("UPDATE candidates SET record = ? WHERE idx = ?", (dumps(rec), idx))])
            self._candidates[idx] = rec

    @property
    def distances_missing(self) -> bool:
        """Whether the state records distances whose file is gone (deleted, not copied)."""
        info = self._distances_file
        return info is not None and not self.path.with_name(info["file"]).is_file()

    @property
    def distances(self) -> torch.Tensor | None:
        """The stored `(K, K)` float64 distance matrix, or `None`."""
        with self._mutex:
            if self._distances is None and self._distances_file is not None:
                self._distances = load_distances(self.path, self._distances_file)
            return None if self._distances is None else self._distances.clone()

    def set_distances(
        self, distances: torch.Tensor | np.ndarray | Sequence[Sequence[float]]
    ) -> None:
        """Store the `(K, K)` distances between the candidates, in index order.

        They go to their own file (`<path>.distances.<sha256>.npy`), written
        once, which the database then points to.
        """
        with self._mutex:
            self._check_open()
            d = float64_tensor(distances)
            k = len(self._candidates)
            if d.shape != (k, k):
                raise ArgumentError(
                    f"Expected `distances` of shape ({k}, {k}) for {k} candidates, got "
                    f"{tuple(d.shape)}."
                )
            info = write_distances(self.path, d)
            self._commit([self._set_meta("distances_file", info)])
            old = self._distances_file
            self._distances_file, self._distances = info, d.clone()
            if old is not None and old["file"] != info["file"]:
                self.path.with_name(old["file"]).unlink(missing_ok=True)

    def clear(self) -> None:
        """Forget the candidates, distances and configuration of a state with no returns.

        For restarting in place a run that failed before its first return.

        Raises:
            ValueError: the log holds returns (they are never dropped).
        """
        with self._mutex:
            self._check_open()
            if self._observations:
                raise ArgumentError(
                    f"Expected no returns in {self.path} to clear it, got "
                    f"{len(self._observations)}; returns are never dropped."
                )
            self._commit(
                [
                    ("DELETE FROM candidates", ()),
                    self._set_meta("config", {}),
                    self._set_meta("distances_file", None),
                ]
            )
            old = self._distances_file
            self._config, self._candidates, self._cand_index = {}, [], {}
            self._distances_file, self._distances = None, None
            if old is not None:
                self.path.with_name(old["file"]).unlink(missing_ok=True)

    # ---------------------------------------------------------------- config

    @property
    def config(self) -> dict[str, Any]:
        """Recorded configuration (a decoded copy)."""
        return decode(json.loads(json.dumps(self._config)))

    def update_config(self, **values: Any) -> None:
        """Merge `values` into the recorded configuration."""
        with self._mutex:
            self._check_open()
            config = {**self._config, **encode(values)}
            self._commit([self._set_meta("config", config)])
            self._config = config

    def replay(self, selector: Any, *, start: int = 0, stop: int | None = None) -> int:
        """Deprecated: feed the logged returns to `selector.observe(index, value)`, in order.

        The store returns what was observed and no longer drives a selector; this goes in
        0.3. Replay :attr:`observations` instead (`for o in store.observations[start:stop]:
        selector.observe(o.index, o.value)`), or build the run's selector with
        :meth:`torchrl_aops.workflow.rundir.RunDir.selector`.
        """
        warnings.warn(
            "`SelectionStore.replay` is deprecated and goes in torchrl_aops 0.3: the store no "
            "longer drives a selector; replay `store.observations` (`selector.observe(o.index, "
            "o.value)` for each) or use `RunDir(out).selector(store)`.",
            DeprecationWarning,
            stacklevel=2,
        )
        from ..run._replay import replay

        return replay(self, selector, start=start, stop=stop)


def has_run_state(out_dir: str | os.PathLike) -> bool:
    """Whether the output directory `out_dir` holds a run's state (either format)."""
    out = Path(out_dir)
    return (out / STATE_FILE).is_file() or (out / LEGACY_STATE_FILE).is_file()


def open_run_store(out_dir: str | os.PathLike) -> SelectionStore:
    """The store of the run in `out_dir`, migrating a 0.1 `state.json` the first time."""
    out = Path(out_dir)
    return SelectionStore(out / STATE_FILE, migrate_from=out / LEGACY_STATE_FILE)
