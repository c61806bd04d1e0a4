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
:mod:`torchrl_aops.workflow.pipeline`).

The `(K, K)` policy distances live in their own file next to it
(`<file>.distances.npy`, written once per candidate set, checked by its
SHA-256 on reading). Every mutating call is one committed transaction, fsynced
before it returns, whose cost does not grow with the number of candidates or
of logged returns: recording the 10,000th return at K=1000 costs what the
first did (`benchmarks/store_write.py`). The observation log is the source of
truth: a selector is rebuilt by replaying it (:meth:`SelectionStore.replay`),
and an observation id recorded twice (a worker retrying after a crash) is
stored once.

A JSON state file written by torchrl_aops 0.1 (format version 1) is migrated
on opening: pass it as `path` (it is converted in place, the JSON kept as
`<file>.v1.bak`) or as `migrate_from` of a new database (it is renamed
`<file>.migrated`). :func:`read_state` reads either kind without taking the
lock, e.g. to inspect a running selection.

One process at a time owns a state: the store holds an exclusive
`fcntl.flock` on `<file>.lock` for its whole life and a second process gets a
:class:`StateLockedError` naming the file and the PID holding it. The kernel
drops the lock when the holder dies, even by `SIGKILL`.

Network file systems: keep the state on a disk local to the process that
writes it. `flock` is advisory and, on NFS, either emulated with POSIX locks
or local to one client, and SQLite's write-ahead log needs shared memory that
all its users map on one host; neither the lock nor the log's durability holds
for two machines writing one file over NFS, SMB or a FUSE mount. In a cluster
run only the driver writes the state (workers return results to it), so the
output directory belongs on the driver's local disk.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import socket
import sqlite3
import sys
import threading
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import (
    ArgumentError,
    ArgumentTypeError,
    ClosedError,
    MissingFileError,
    NotFoundError,
    OutOfRangeError,
    StateCorruptError,
    StateLockedError,
    UnsupportedPlatformError,
)
from ..selection.returns import MAX_ABS_RETURN, check_return
from .files import atomic_write_bytes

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

FORMAT = "torchrl_aops.selection_state"
FORMAT_VERSION = 2
_LEGACY_VERSION = 1
_SQLITE_MAGIC = b"SQLite format 3\x00"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS candidates (
    idx INTEGER PRIMARY KEY, id TEXT NOT NULL UNIQUE, record TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS observations (
    seq INTEGER PRIMARY KEY, id TEXT NOT NULL UNIQUE, candidate TEXT NOT NULL,
    idx INTEGER NOT NULL, value REAL NOT NULL, seed INTEGER, timestamp TEXT NOT NULL,
    info TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS reservations (seed INTEGER PRIMARY KEY, record TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS retractions (
    seq INTEGER PRIMARY KEY, id TEXT NOT NULL UNIQUE, timestamp TEXT NOT NULL,
    info TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS trace (
    seq INTEGER PRIMARY KEY, observation_id TEXT NOT NULL UNIQUE, record TEXT NOT NULL
);
"""


@dataclass(frozen=True)
class Observation:
    """One observed episodic return.

    Attributes:
        id: unique observation id (a uuid4 hex unless given).
        candidate: id of the candidate that ran the episode.
        index: index of that candidate in the store.
        value: the return fed to the selector (discounted episodic return).
        seed: episode seed, or `None` if unknown.
        timestamp: ISO 8601 UTC time the observation was recorded.
        info: extra JSON-compatible details (undiscounted return, length, ...).
    """

    id: str
    candidate: str
    index: int
    value: float
    seed: int | None
    timestamp: str
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible record."""
        return asdict(self)


def _now() -> str:
    return datetime.now(UTC).isoformat()


def _is_tensor(value: Any) -> bool:
    """Whether `value` is a torch tensor (it can be one only once torch has been imported)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(value, torch.Tensor)


def _encode(value: Any) -> Any:
    """Make tensors, arrays and numpy scalars JSON-compatible (reversible by `_decode`)."""
    if _is_tensor(value):
        t = value.detach().cpu()
        return {
            "__tensor__": t.tolist(),
            "dtype": str(t.dtype).removeprefix("torch."),
            "shape": list(t.shape),
        }
    if isinstance(value, np.ndarray):
        import torch

        return _encode(torch.from_numpy(np.ascontiguousarray(value)))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_encode(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise ArgumentTypeError(
        "Expected JSON-compatible state (numbers, strings, lists, dicts, tensors), got "
        f"{type(value).__name__}."
    )


def _decode(value: Any) -> Any:
    if isinstance(value, dict):
        if "__tensor__" in value:
            import torch

            dtype = getattr(torch, value["dtype"])
            return torch.tensor(value["__tensor__"], dtype=dtype).reshape(value["shape"])
        return {k: _decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value


def _optional_float(value: Any, name: str) -> float | None:
    if value is None:
        return None
    if _is_tensor(value):
        value = value.item()
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ArgumentTypeError(
            f"Expected `{name}` to be a number or None, got {type(value).__name__}."
        ) from err
    if not math.isfinite(out):
        raise ArgumentError(f"Expected `{name}` to be finite, got {out}.")
    if abs(out) > MAX_ABS_RETURN:  # what a selector built from the store would refuse
        raise ArgumentError(
            f"Expected `{name}` with magnitude at most {MAX_ABS_RETURN:g}, got {out:g}."
        )
    return out


def _float64_tensor(values: Any) -> torch.Tensor:
    """`values` (a tensor, an array or nested lists) as a float64 tensor."""
    import torch

    return torch.as_tensor(np.asarray(values, dtype=np.float64))


def _dumps(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"))


def _is_sqlite(path: Path) -> bool:
    with path.open("rb") as f:
        return f.read(len(_SQLITE_MAGIC)) == _SQLITE_MAGIC


def _read_legacy(path: Path) -> dict[str, Any]:
    """A JSON state of format version 1, its log deduplicated by id (first kept)."""
    try:
        with path.open(encoding="utf-8") as f:
            state = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StateCorruptError(
            f"Selection state {path} is neither a SQLite selection state nor valid JSON ({err}); "
            "it was edited or written by another tool. Restore it from a copy or start a new "
            "state file."
        ) from err
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise StateCorruptError(
            f"Expected {path} to be a selection state with format {FORMAT!r}, "
            f"got {state.get('format') if isinstance(state, dict) else type(state).__name__!r}."
        )
    if state.get("version") != _LEGACY_VERSION:
        raise StateCorruptError(
            f"Expected a JSON selection state of version {_LEGACY_VERSION} in {path}, got "
            f"{state.get('version')!r}; upgrade torchrl_aops."
        )
    seen: set[str] = set()
    observations = []
    for record in state.get("observations", []):
        if record["id"] not in seen:
            seen.add(record["id"])
            observations.append(record)
    state["observations"] = observations
    return state


def _fcntl() -> Any:
    """`fcntl`, imported when a store opens (so `import torchrl_aops` works everywhere)."""
    try:
        import fcntl
    except ImportError:
        raise UnsupportedPlatformError(
            "SelectionStore locks its state file with fcntl.flock, which this platform "
            f"({sys.platform}) lacks; run the selection under Linux or macOS (on Windows: WSL). "
            "The selector itself (torchrl_aops.ActivePolicySelector) works without it."
        ) from None
    return fcntl


def _flock(lock_path: Path, target: Path) -> int:
    """Take the exclusive lock of `target` on `lock_path`; its file descriptor."""
    fcntl = _fcntl()
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            text = os.pread(fd, 4096, 0).decode(errors="replace")
        finally:
            os.close(fd)
        pid, holder = None, ""
        try:
            info = json.loads(text)
            pid, holder = int(info["pid"]), str(info.get("host", ""))
        except (ValueError, KeyError, TypeError):
            pass
        raise StateLockedError(target, pid, holder) from None
    os.ftruncate(fd, 0)
    os.pwrite(
        fd,
        json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": _now()}).encode(),
        0,
    )
    os.fsync(fd)
    return fd


def _unlock(fd: int) -> None:
    fcntl = _fcntl()
    try:
        os.ftruncate(fd, 0)
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _reservation_rows(conn: sqlite3.Connection) -> list[tuple[str]]:
    tables = {n for (n,) in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    if "reservations" not in tables:  # a state written before reservations (read-only)
        return []
    return conn.execute("SELECT record FROM reservations ORDER BY seed").fetchall()


def _read_connection(path: Path) -> sqlite3.Connection:
    """A connection that only reads (read-only, unless a killed writer's log needs recovery)."""
    try:
        conn = sqlite3.connect(f"{path.as_uri()}?mode=ro", uri=True, timeout=30.0)
        conn.execute("SELECT 1 FROM sqlite_master").fetchall()
        return conn
    except sqlite3.OperationalError:
        # A read-only connection cannot recover the write-ahead log left by a
        # killed writer; a plain one can (and only reads here).
        return sqlite3.connect(path, timeout=30.0)


def _damaged(path: Path, err: sqlite3.DatabaseError) -> StateCorruptError:
    """SQLite's refusal of a damaged file (truncated, overwritten), naming the file."""
    return StateCorruptError(
        f"Selection state {path} cannot be read: SQLite says {str(err)!r} (the file is "
        "damaged, e.g. truncated or overwritten). Restore it from a copy, or start a new run "
        "in another output directory; it was left as it is.",
        path=path,
    )


def _connect(path: Path, *, create: bool) -> sqlite3.Connection:
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=30.0)
    if not create:
        tables = {n for (n,) in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not {"meta", "candidates", "observations"} <= tables:
            conn.close()
            raise StateCorruptError(
                f"Selection state {path} is a SQLite file without a readable selection state "
                f"(tables: {sorted(tables)}); restore it from a copy or start a new state file."
            )
    # Write-ahead log mode is set by the first write (`_wal`): a store opened only to read
    # (a refused call, `status`) leaves the file's bytes as they were.
    conn.execute("PRAGMA synchronous=FULL")  # fsync the log at every commit
    conn.executescript(_SCHEMA)  # writes only to a state older than one of its tables
    return conn


def _wal(conn: sqlite3.Connection) -> bool:
    """Put the database in write-ahead log mode; whether it is in it."""
    (mode,) = conn.execute("PRAGMA journal_mode=WAL").fetchone()
    return str(mode).lower() == "wal"


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _distances_bytes(distances: torch.Tensor) -> bytes:
    buf = io.BytesIO()
    np.save(buf, distances.numpy(), allow_pickle=False)
    return buf.getvalue()


def _observation(row: Sequence[Any]) -> Observation:
    oid, cand, idx, value, seed, ts, info = row
    return Observation(oid, cand, int(idx), float(value), seed, ts, json.loads(info))


_OBS_COLUMNS = "id, candidate, idx, value, seed, timestamp, info"


def _read_db(conn: sqlite3.Connection, path: Path) -> dict[str, Any]:
    """Everything but the distances, from an open database."""
    try:
        meta = {k: json.loads(v) for k, v in conn.execute("SELECT key, value FROM meta")}
    except sqlite3.DatabaseError as err:
        raise StateCorruptError(
            f"Selection state {path} is a SQLite file without a readable selection state ({err}); "
            "restore it from a copy or start a new state file."
        ) from err
    if meta.get("format") != FORMAT:
        raise StateCorruptError(
            f"Expected {path} to be a selection state with format {FORMAT!r}, "
            f"got {meta.get('format')!r}."
        )
    if meta.get("version") != FORMAT_VERSION:
        raise StateCorruptError(
            f"Expected selection state version {FORMAT_VERSION} in {path}, got "
            f"{meta.get('version')!r}; upgrade torchrl_aops."
        )
    candidates = [
        json.loads(r) for (r,) in conn.execute("SELECT record FROM candidates ORDER BY idx")
    ]
    observations = [
        _observation(row)
        for row in conn.execute(f"SELECT {_OBS_COLUMNS} FROM observations ORDER BY seq")
    ]
    tables = {n for (n,) in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    retractions = (
        [
            {"id": oid, "timestamp": ts, "info": json.loads(info)}
            for oid, ts, info in conn.execute(
                "SELECT id, timestamp, info FROM retractions ORDER BY seq"
            )
        ]
        if "retractions" in tables  # a state written before retractions existed has none
        else []
    )
    trace = (
        [json.loads(r) for (r,) in conn.execute("SELECT record FROM trace ORDER BY seq")]
        if "trace" in tables  # nor one written before the trace
        else []
    )
    return {
        **meta,
        "candidates": candidates,
        "observations": observations,
        "retractions": retractions,
        "trace": trace,
    }


def _load_distances(path: Path, info: Mapping[str, Any] | None) -> torch.Tensor | None:
    if info is None:
        return None
    file = path.with_name(info["file"])
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise StateCorruptError(
            f"The distances of selection state {path} should be in {file}, which is missing; "
            "restore it, or compute them again: `torchrl-aops select --resume` with the run's "
            "inputs does (from its cached fingerprints), or `set_distances` in Python."
        ) from None
    if hashlib.sha256(data).hexdigest() != info["sha256"]:
        raise StateCorruptError(
            f"Expected {file} to hold the distances recorded in {path} (sha256 "
            f"{info['sha256'][:12]}...), got a file with other content; restore it or compute "
            "the distances again."
        )
    array = np.load(io.BytesIO(data), allow_pickle=False)
    import torch

    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64))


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
    if not _is_sqlite(path):
        state = _read_legacy(path)
        d = state.get("distances")
        state["distances"] = None if d is None else _float64_tensor(d)
        state.setdefault("trace", [])
        return state
    try:
        conn = _read_connection(path)
        try:
            state = _read_db(conn, path)
        finally:
            conn.close()
    except sqlite3.DatabaseError as err:
        raise _damaged(path, err) from err
    gone = {r["id"] for r in state["retractions"]}
    state["observations"] = [o.to_dict() for o in state["observations"] if o.id not in gone]
    state["distances"] = _load_distances(path, state.pop("distances_file", None))
    return state


class SelectionStore:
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
        self._lock_fd = _flock(self.lock_path, self.path)
        try:
            self._remove_stale_temporaries()
            created = False
            if self.path.exists() and not _is_sqlite(self.path):
                self._migrate(_read_legacy(self.path), source=None)
            elif (
                not self.path.exists() and migrate_from is not None and Path(migrate_from).exists()
            ):
                source = Path(migrate_from).expanduser().absolute()
                fd = _flock(source.with_name(source.name + ".lock"), source)
                try:
                    self._migrate(_read_legacy(source), source=source)
                finally:
                    _unlock(fd)
            else:
                created = not self.path.exists()
            self._conn = _connect(self.path, create=created)
            # A state left in WAL mode (a writer killed before closing) is folded back on close.
            (mode,) = self._conn.execute("PRAGMA journal_mode").fetchone()
            self._in_wal = str(mode).lower() == "wal"
            if created:
                self._initialise(self._conn, {"created_at": _now()})
            self._load()
            if config is not None:
                self.update_config(**dict(config))
        except sqlite3.DatabaseError as err:
            self.close()
            raise _damaged(self.path, err) from err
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
        self._frozen_reservations: list[dict[str, Any]] | None = None
        if not self.path.is_file():
            raise MissingFileError(
                f"Expected a selection state at {str(self.path)!r}; there is none.",
                path=self.path,
            )
        if not _is_sqlite(self.path):
            raise StateCorruptError(
                f"{self.path} is a selection state of torchrl_aops 0.1; `select --resume` "
                "migrates it, then it can be read.",
                path=self.path,
            )
        try:
            conn = _read_connection(self.path)
            try:
                self._load(conn, cleanup=False)
                self._frozen_reservations = [json.loads(r) for (r,) in _reservation_rows(conn)]
            finally:
                conn.close()
        except sqlite3.DatabaseError as err:
            raise _damaged(self.path, err) from err
        return self

    # ------------------------------------------------------------- lifecycle

    @staticmethod
    def _initialise(conn: sqlite3.Connection, meta: Mapping[str, Any]) -> None:
        base = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "config": {},
            "next_seed": 0,
            "distances_file": None,
        }
        conn.execute("BEGIN IMMEDIATE")
        conn.executemany(
            "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
            [(k, _dumps(v)) for k, v in {**base, **meta}.items()],
        )
        conn.execute("COMMIT")

    def _migrate(self, legacy: dict[str, Any], *, source: Path | None) -> None:
        """Write `legacy` (a version-1 JSON state) as a database at `self.path`, atomically."""
        tmp = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:8]}.migrate.tmp")
        try:
            conn = sqlite3.connect(tmp, isolation_level=None)
            try:
                conn.executescript(_SCHEMA)
                meta = {
                    "created_at": legacy.get("created_at", _now()),
                    "config": legacy.get("config", {}),
                    "next_seed": int(legacy.get("next_seed", 0)),
                    "migrated_from": {"version": _LEGACY_VERSION, "at": _now()},
                }
                d = legacy.get("distances")
                if d is not None:
                    meta["distances_file"] = self._write_distances(_float64_tensor(d))
                self._initialise(conn, meta)
                conn.execute("BEGIN IMMEDIATE")
                conn.executemany(
                    "INSERT INTO candidates (idx, id, record) VALUES (?, ?, ?)",
                    [(i, c["id"], _dumps(c)) for i, c in enumerate(legacy.get("candidates", []))],
                )
                conn.executemany(
                    f"INSERT INTO observations ({_OBS_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?)",
                    [
                        (
                            o["id"],
                            o["candidate"],
                            o["index"],
                            o["value"],
                            o.get("seed"),
                            o["timestamp"],
                            _dumps(o.get("info", {})),
                        )
                        for o in legacy["observations"]
                    ],
                )
                conn.execute("COMMIT")
            finally:
                conn.close()
            with tmp.open("rb") as f:
                os.fsync(f.fileno())
            json_file = self.path if source is None else source
            kept = json_file.with_name(
                json_file.name + (".v1.bak" if source is None else ".migrated")
            )
            if source is None:
                kept.unlink(missing_ok=True)
                os.link(self.path, kept)  # the JSON stays readable under its new name
                os.replace(tmp, self.path)
            else:
                os.replace(tmp, self.path)
                os.replace(source, kept)
            _fsync_dir(self.path.parent)
        finally:
            tmp.unlink(missing_ok=True)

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
                    _unlock(self._lock_fd)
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
        state = _read_db(self._check_open() if conn is None else conn, self.path)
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

    def _commit(self, statements: Sequence[tuple[str, Sequence[Any]]]) -> sqlite3.Cursor:
        """Run `statements` in one transaction, durable on return; the last cursor."""
        conn = self._check_open()
        if not self._in_wal:
            self._in_wal = _wal(conn)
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
        return "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, _dumps(value))

    def _write_distances(self, distances: torch.Tensor) -> dict[str, Any]:
        data = _distances_bytes(distances)
        digest = hashlib.sha256(data).hexdigest()
        name = f"{self.path.name}.distances.{digest[:16]}.npy"
        atomic_write_bytes(self.path.with_name(name), data)
        return {"file": name, "sha256": digest, "shape": list(distances.shape)}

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
                        rec[key] = _optional_float(rec[key], f"{key} of candidate {cid!r}")
                rec = _encode(rec)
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
                        (self._cand_index.get(cid, new_index.get(cid)), cid, _dumps(rec)),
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
                "ope": _optional_float(value, "value"),
                "ope_stderr": _optional_float(stderr, "stderr"),
            }
            self._commit([("UPDATE candidates SET record = ? WHERE idx = ?", (_dumps(rec), idx))])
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
                self._distances = _load_distances(self.path, self._distances_file)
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
            d = _float64_tensor(distances)
            k = len(self._candidates)
            if d.shape != (k, k):
                raise ArgumentError(
                    f"Expected `distances` of shape ({k}, {k}) for {k} candidates, got "
                    f"{tuple(d.shape)}."
                )
            info = self._write_distances(d)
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
        return _decode(json.loads(json.dumps(self._config)))

    def update_config(self, **values: Any) -> None:
        """Merge `values` into the recorded configuration."""
        with self._mutex:
            self._check_open()
            config = {**self._config, **_encode(values)}
            self._commit([self._set_meta("config", config)])
            self._config = config

    def reserve_seeds(self, n: int = 1) -> list[int]:
        """Hand out `n` episode seeds never handed out before by this state.

        The counter is saved before returning, so a resumed run does not reuse
        the seeds of episodes that were started but never recorded.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ArgumentError(f"Expected `n` to be a positive integer, got {n!r}.")
        with self._mutex:
            self._check_open()
            start = self._next_seed
            self._commit([self._set_meta("next_seed", start + n)])
            self._next_seed = start + n
            return list(range(start, start + n))

    @property
    def num_reserved(self) -> int:
        """Slots handed out so far (by :meth:`reserve` and :meth:`reserve_seeds`)."""
        return self._next_seed

    def reserve_many(
        self, candidates: Sequence[int | str], *, info: Mapping[str, Any] | None = None
    ) -> list[dict[str, Any]]:
        """Reserve one slot per entry of `candidates`, all in one transaction (see :meth:`reserve`).

        The batch is on disk whole when this returns, or not at all: a
        process killed during the call leaves no part of it reserved.

        Returns:
            The reservation records, in the order of `candidates`.
        """
        with self._mutex:
            self._check_open()
            indices = [self.index(c) for c in candidates]  # all checked before any is written
            start, now = self._next_seed, _now()
            extra = _encode(dict(info or {}))
            records = [
                {
                    "candidate": self._candidates[idx]["id"],
                    "index": idx,
                    "seed": start + i,
                    "timestamp": now,
                    "info": extra,
                }
                for i, idx in enumerate(indices)
            ]
            if not records:
                return []
            self._commit(
                [
                    self._set_meta("next_seed", start + len(records)),
                    *(
                        (
                            "INSERT INTO reservations (seed, record) VALUES (?, ?)",
                            (r["seed"], _dumps(r)),
                        )
                        for r in records
                    ),
                ]
            )
            self._next_seed = start + len(records)
            return [dict(r) for r in records]

    def release(self, slots: Sequence[int], seed_of: Any = None) -> list[dict[str, Any]]:
        """Free reserved slots that will never be run: they stop being pending.

        A released slot no longer counts against a budget, and every later
        suggestion stops conditioning on it; its number is never handed out
        again. The reservation row keeps its record, with a `"released"`
        time added. One transaction for all `slots`; a slot released before
        is left as it is (a retry).

        Args:
            slots: slot numbers (the reservations' `"seed"`).
            seed_of: maps a slot to the seed its observation is recorded with
                (identity if `None`), as in :meth:`pending_reservations`.

        Returns:
            The updated reservation records, in the order of `slots`; one released
            before has `"already_released": True` (and its first release time).

        Raises:
            KeyError: a slot was never reserved.
            ValueError: a slot already has a recorded return (retract the
                return instead).
        """
        with self._mutex:
            self._check_open()
            found = {r["seed"]: r for r in self.reservations}
            observed = {o.seed for o in self._observations}
            fn = seed_of or (lambda s: s)
            now, out, changed = _now(), [], []
            for slot in slots:
                if int(slot) not in found:
                    raise NotFoundError(
                        f"Slot {slot} was never reserved in {self.path} ({self._next_seed} "
                        "handed out); use a slot listed by `status`."
                    )
                record = dict(found[int(slot)])
                if "released" in record:
                    out.append({**record, "already_released": True})  # a retry: unchanged
                    continue
                seed = fn(record["seed"])
                if seed in observed:
                    gone = [o.id for o in self._observations if o.seed == seed]
                    if all(i in self._retracted for i in gone):
                        raise ArgumentError(
                            f"Slot {slot}'s return ({', '.join(gone)}) was retracted; the slot "
                            "stays used and cannot be released: ask for a new one (`suggest`)."
                        )
                    raise ArgumentError(
                        f"Slot {slot} already has a recorded return; retract the return "
                        "(`torchrl-aops retract`) instead of releasing its slot."
                    )
                record["released"] = now
                changed.append(record)
                out.append(record)
            if changed:
                self._commit(
                    [
                        (
                            "UPDATE reservations SET record = ? WHERE seed = ?",
                            (_dumps(r), r["seed"]),
                        )
                        for r in changed
                    ]
                )
            return out

    def reserve(
        self, candidate: int | str, *, info: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """Reserve the next slot (numbered by the record's `"seed"`) for an episode of `candidate`.

        Slots are numbered 0, 1, 2, ... in the order they are reserved, by
        `select` and by operators alike; the episode of slot `n` of a run
        seeded `s` is played with seed `torchrl_aops.workflow.loop.episode_seed(s, n)`.
        The reservation (candidate, slot, time, `info`) is on disk when this
        returns, in the same write as the counter, so two callers never get
        the same slot. It stays pending until an observation with its seed is
        recorded (see :meth:`pending_reservations`).

        Returns:
            The reservation record `{"candidate", "index", "seed", "timestamp", "info"}`.
        """
        with self._mutex:
            self._check_open()
            idx = self.index(candidate)
            seed = self._next_seed
            record = {
                "candidate": self._candidates[idx]["id"],
                "index": idx,
                "seed": seed,
                "timestamp": _now(),
                "info": _encode(dict(info or {})),
            }
            self._commit(
                [
                    self._set_meta("next_seed", seed + 1),
                    (
                        "INSERT INTO reservations (seed, record) VALUES (?, ?)",
                        (seed, _dumps(record)),
                    ),
                ]
            )
            self._next_seed = seed + 1
            return dict(record)

    @property
    def reservations(self) -> tuple[dict[str, Any], ...]:
        """Every reservation made by :meth:`reserve`, in order (copies)."""
        with self._mutex:
            if self._frozen_reservations is not None:  # a store read by `read_only`
                return tuple(dict(r) for r in self._frozen_reservations)
            rows = _reservation_rows(self._check_open())
        return tuple(json.loads(r) for (r,) in rows)

    def pending_reservations(self, seed_of: Any = None) -> tuple[dict[str, Any], ...]:
        """Reservations neither released nor with an observation of their seed yet.

        A slot whose return was retracted is not pending again: its episode ran.

        Args:
            seed_of: maps a reservation's seed to the seed its observation is
                recorded with (identity if `None`).
        """
        observed = {o.seed for o in self._observations}
        fn = seed_of or (lambda s: s)
        return tuple(
            r for r in self.reservations if "released" not in r and fn(r["seed"]) not in observed
        )

    # ---------------------------------------------------------- observations

    @property
    def observations(self) -> tuple[Observation, ...]:
        """The returns the selector sees: the log in recorded order, less retracted entries."""
        return tuple(self._live)

    @property
    def retractions(self) -> tuple[dict[str, Any], ...]:
        """`{"id", "timestamp", "info"}` of each retracted observation, in retraction order."""
        return tuple(dict(r) for r in self._retracted.values())

    @property
    def num_logged(self) -> int:
        """Every observation ever recorded, the retracted ones included (never decreases)."""
        return len(self._observations)

    def __len__(self) -> int:
        return len(self._live)

    def __contains__(self, observation_id: object) -> bool:
        """Whether the id was ever recorded (a retracted id stays taken)."""
        return observation_id in self._obs_index

    def observation(self, observation_id: str) -> Observation:
        """The logged observation with this id (retracted or not).

        Raises:
            KeyError: no observation has this id.
        """
        if observation_id not in self._obs_index:
            shown = ", ".join(repr(o.id) for o in self._live[-3:])
            raise NotFoundError(
                f"No observation {observation_id!r} in {self.path} ({len(self._live)} returns"
                + (f"; the last: {shown}" if shown else "")
                + "); use an id printed by `observe` or listed by `report`."
            )
        return self._observations[self._obs_index[observation_id]]

    def retract(self, observation_id: str, *, info: Mapping[str, Any] | None = None) -> Observation:
        """Withdraw a logged return: it stays in the log, marked, and no selector sees it.

        The retraction is a row of its own (with its time and `info`), written
        in one transaction; the observation row is never changed or deleted,
        so the log stays append-only and a replay (a resumed run, `status`,
        `report`) gives the selector that never saw the return. Its id stays
        taken, and the slot of its seed stays used: run the episode again as a
        new one. Retracting an id again returns it unchanged (a retry).

        Returns:
            The retracted :class:`Observation`.

        Raises:
            KeyError: no observation has this id.
        """
        with self._mutex:
            self._check_open()
            obs = self.observation(str(observation_id))
            if obs.id in self._retracted:
                return obs
            record = {"id": obs.id, "timestamp": _now(), "info": _encode(dict(info or {}))}
            self._commit(
                [
                    (
                        "INSERT INTO retractions (id, timestamp, info) VALUES (?, ?, ?)",
                        (obs.id, record["timestamp"], _dumps(record["info"])),
                    )
                ]
            )
            self._retracted[obs.id] = record
            self._live = [o for o in self._live if o.id != obs.id]
            return obs

    def record(
        self,
        candidate: int | str,
        value: float,
        *,
        seed: int | None = None,
        observation_id: str | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> Observation:
        """Append one episodic return to the log, durably.

        Args:
            candidate: id or index of the candidate that ran the episode.
            value: the (discounted) episodic return.
            seed: the episode seed.
            observation_id: unique id of this episode; a retry with an id
                already in the log returns the stored observation unchanged.
            info: extra JSON-compatible details.

        Returns:
            The stored :class:`Observation`; it is on disk when this returns.

        Raises:
            ValueError: `value` is not finite or beyond `1e100` in magnitude (what
                a selector would refuse when the log is replayed), or
                `observation_id` is already in the log for another candidate,
                value or seed.
        """
        with self._mutex:
            self._check_open()
            idx = self.index(candidate)
            cid = self._candidates[idx]["id"]
            val = check_return(value, of=f"candidate {cid!r}")  # what a selector accepts
            if seed is not None and (
                isinstance(seed, bool) or not isinstance(seed, (int, np.integer))
            ):
                raise ArgumentTypeError(
                    f"Expected `seed` to be an int or None, got {type(seed).__name__}."
                )
            seed = None if seed is None else int(seed)
            if seed is not None and not -(2**63) <= seed < 2**63:  # an SQLite INTEGER
                raise ArgumentError(f"Expected `seed` to fit in 64 bits, got {seed}.")
            oid = uuid.uuid4().hex if observation_id is None else str(observation_id)
            if oid in self._retracted:
                raise ArgumentError(
                    f"Observation id {oid!r} was retracted at {self._retracted[oid]['timestamp']}; "
                    "its id stays taken: record the episode again under a new id."
                )
            if oid in self._obs_index:
                return self._same_as_logged(
                    self._observations[self._obs_index[oid]], cid, val, seed
                )
            obs = Observation(oid, cid, idx, val, seed, _now(), _encode(dict(info or {})))
            cursor = self._commit(
                [
                    (
                        f"INSERT OR IGNORE INTO observations ({_OBS_COLUMNS}) "
                        "VALUES (?, ?, ?, ?, ?, ?, ?)",
                        (oid, cid, idx, val, seed, obs.timestamp, _dumps(obs.info)),
                    )
                ]
            )
            if cursor.rowcount == 0:  # in the file but not in memory: cannot happen to an owner
                row = self._conn.execute(
                    f"SELECT {_OBS_COLUMNS} FROM observations WHERE id = ?", (oid,)
                ).fetchone()
                return self._same_as_logged(_observation(row), cid, val, seed)
            self._obs_index[oid] = len(self._observations)
            self._observations.append(obs)
            self._live.append(obs)
            return obs

    @staticmethod
    def _same_as_logged(
        existing: Observation, cid: str, val: float, seed: int | None
    ) -> Observation:
        if (existing.candidate, existing.value, existing.seed) != (cid, val, seed):
            raise ArgumentError(
                f"Observation id {existing.id!r} is already recorded for candidate "
                f"{existing.candidate!r} with value {existing.value} and seed {existing.seed}, "
                f"got candidate {cid!r}, value {val}, seed {seed}; observation ids must be "
                "unique per episode."
            )
        return existing

    # ----------------------------------------------------------------- trace

    @property
    def trace(self) -> tuple[dict[str, Any], ...]:
        """The trace entries (:meth:`add_trace`), in the order they were added (copies).

        The entry of a return retracted since has `"retracted": True`.
        """
        gone = self._retracted
        return tuple(
            {**t, "retracted": True} if str(t["observation_id"]) in gone else dict(t)
            for t in self._trace
        )

    def traced(self, observation_id: str) -> bool:
        """Whether the observation with this id has a trace entry."""
        return str(observation_id) in self._traced

    def add_trace(self, observation_id: str, record: Mapping[str, Any]) -> dict[str, Any]:
        """Append what was reported after the return `observation_id`, durably.

        A second entry for the same observation is not written: the first one is
        returned (a retry after a crash).

        Args:
            observation_id: the id of a logged return.
            record: JSON-compatible numbers and strings (`step`, `recommended`,
                `posterior_mean`, ...); stored with `observation_id` added.

        Returns:
            The stored entry.

        Raises:
            KeyError: no observation has this id.
        """
        with self._mutex:
            self._check_open()
            oid = self.observation(str(observation_id)).id  # raises for an unknown id
            if oid in self._traced:
                return dict(next(t for t in self._trace if t["observation_id"] == oid))
            entry = {**_encode(dict(record)), "observation_id": oid}
            self._commit(
                [
                    (
                        "INSERT OR IGNORE INTO trace (observation_id, record) VALUES (?, ?)",
                        (oid, _dumps(entry)),
                    )
                ]
            )
            self._trace.append(entry)
            self._traced.add(oid)
            return dict(entry)

    def replay(self, selector: Any, *, start: int = 0, stop: int | None = None) -> int:
        """Feed the logged returns to `selector.observe(index, value)`, in order.

        Retracted returns are skipped (`start` and `stop` count the others).

        Args:
            selector: anything with `observe(index, value)`, such as an
                `ActivePolicySelector` over the candidates in index order.
            start: number of leading observations to skip (already observed).
            stop: replay up to this position (default: to the end).

        Returns:
            The number of observations replayed.

        Raises:
            ValueError: the selector refuses a logged return (one written
                before every door checked returns); the message names it and
                how to retract it.
        """
        records = self._live[start:stop]
        for record in records:
            try:
                selector.observe(record.index, record.value)
            except (TypeError, ValueError) as err:
                raise ArgumentError(
                    f"The log of {self.path} holds a return the selector refuses (observation "
                    f"{record.id!r}): {err} Retract it with `torchrl-aops retract "
                    f"{self.path.parent} {record.id}` (it stays in the log, unused)."
                ) from err
        return len(records)


def has_run_state(out_dir: str | os.PathLike) -> bool:
    """Whether the output directory `out_dir` holds a run's state (either format)."""
    out = Path(out_dir)
    return (out / STATE_FILE).is_file() or (out / LEGACY_STATE_FILE).is_file()


def open_run_store(out_dir: str | os.PathLike) -> SelectionStore:
    """The store of the run in `out_dir`, migrating a 0.1 `state.json` the first time."""
    out = Path(out_dir)
    return SelectionStore(out / STATE_FILE, migrate_from=out / LEGACY_STATE_FILE)
