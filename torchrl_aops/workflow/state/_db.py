"""The SQLite database of a state: its schema, its connections and reading it whole.

One database (stdlib :mod:`sqlite3`), write-ahead log mode once written,
`synchronous=FULL`: every commit is fsynced before it returns.
"""

from __future__ import annotations

import json
import os
import sqlite3
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ...errors import StateCorruptError
from ._codec import dumps
from ._records import Observation

FORMAT = "torchrl_aops.selection_state"
FORMAT_VERSION = 2
_SQLITE_MAGIC = b"SQLite format 3\x00"

SCHEMA = """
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

OBS_COLUMNS = "id, candidate, idx, value, seed, timestamp, info"


def is_sqlite(path: Path) -> bool:
    with path.open("rb") as f:
        return f.read(len(_SQLITE_MAGIC)) == _SQLITE_MAGIC


def reservation_rows(conn: sqlite3.Connection) -> list[tuple[str]]:
    tables = {n for (n,) in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    if "reservations" not in tables:  # a state written before reservations (read-only)
        return []
    return conn.execute("SELECT record FROM reservations ORDER BY seed").fetchall()


def read_connection(path: Path) -> sqlite3.Connection:
    """A connection that only reads (read-only, unless a killed writer's log needs recovery)."""
    try:
        conn = sqlite3.connect(f"{path.as_uri()}?mode=ro", uri=True, timeout=30.0)
        conn.execute("SELECT 1 FROM sqlite_master").fetchall()
        return conn
    except sqlite3.OperationalError:
        # A read-only connection cannot recover the write-ahead log left by a
        # killed writer; a plain one can (and only reads here).
        return sqlite3.connect(path, timeout=30.0)


def damaged(path: Path, err: sqlite3.DatabaseError) -> StateCorruptError:
    """SQLite's refusal of a damaged file (truncated, overwritten), naming the file."""
    return StateCorruptError(
        f"Selection state {path} cannot be read: SQLite says {str(err)!r} (the file is "
        "damaged, e.g. truncated or overwritten). Restore it from a copy, or start a new run "
        "in another output directory; it was left as it is.",
        path=path,
    )


def connect(path: Path, *, create: bool) -> sqlite3.Connection:
    conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False, timeout=30.0)
    if not create:
        tables = {n for (n,) in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if not {"meta", "candidates", "observations"} <= tables:
            conn.close()
            raise StateCorruptError(
                f"Selection state {path} is a SQLite file without a readable selection state "
                f"(tables: {sorted(tables)}); restore it from a copy or start a new state file."
            )
    # Write-ahead log mode is set by the first write (`wal`): a store opened only to read
    # (a refused call, `status`) leaves the file's bytes as they were.
    conn.execute("PRAGMA synchronous=FULL")  # fsync the log at every commit
    conn.executescript(SCHEMA)  # writes only to a state older than one of its tables
    return conn


def wal(conn: sqlite3.Connection) -> bool:
    """Put the database in write-ahead log mode; whether it is in it."""
    (mode,) = conn.execute("PRAGMA journal_mode=WAL").fetchone()
    return str(mode).lower() == "wal"


def fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def observation_of(row: Sequence[Any]) -> Observation:
    oid, cand, idx, value, seed, ts, info = row
    return Observation(oid, cand, int(idx), float(value), seed, ts, json.loads(info))


def read_db(conn: sqlite3.Connection, path: Path) -> dict[str, Any]:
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
        observation_of(row)
        for row in conn.execute(f"SELECT {OBS_COLUMNS} FROM observations ORDER BY seq")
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


def initialise(conn: sqlite3.Connection, meta: Mapping[str, Any]) -> None:
    """Write the meta rows of a new state (format, version, an empty config, `meta`)."""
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
        [(k, dumps(v)) for k, v in {**base, **meta}.items()],
    )
    conn.execute("COMMIT")
