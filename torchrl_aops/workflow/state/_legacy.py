"""The JSON state of torchrl_aops 0.1 (format version 1): read it, and migrate it once.

A 0.1 state is migrated on opening: given as the store's `path` it is converted in
place (the JSON kept as `<file>.v1.bak`), given as `migrate_from` of a new database it
is renamed `<file>.migrated` afterwards, so that no later run resumes from it. The new
database is written to a temporary file and renamed into place: a kill leaves the old
state, never half a new one.
"""

from __future__ import annotations

import json
import os
import sqlite3
import uuid
from pathlib import Path
from typing import Any

from ...errors import StateCorruptError
from ._codec import dumps, float64_tensor, utc_now
from ._db import FORMAT, OBS_COLUMNS, SCHEMA, fsync_dir, initialise
from ._distances import write_distances

LEGACY_VERSION = 1


def read_legacy(path: Path) -> dict[str, Any]:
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
    if state.get("version") != LEGACY_VERSION:
        raise StateCorruptError(
            f"Expected a JSON selection state of version {LEGACY_VERSION} in {path}, got "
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


def migrate(path: Path, legacy: dict[str, Any], *, source: Path | None) -> None:
    """Write `legacy` (a version-1 JSON state) as a database at `path`, atomically.

    `source`: the JSON file it was read from when that is not `path` itself.
    """
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.migrate.tmp")
    try:
        conn = sqlite3.connect(tmp, isolation_level=None)
        try:
            conn.executescript(SCHEMA)
            meta = {
                "created_at": legacy.get("created_at", utc_now()),
                "config": legacy.get("config", {}),
                "next_seed": int(legacy.get("next_seed", 0)),
                "migrated_from": {"version": LEGACY_VERSION, "at": utc_now()},
            }
            d = legacy.get("distances")
            if d is not None:
                meta["distances_file"] = write_distances(path, float64_tensor(d))
            initialise(conn, meta)
            conn.execute("BEGIN IMMEDIATE")
            conn.executemany(
                "INSERT INTO candidates (idx, id, record) VALUES (?, ?, ?)",
                [(i, c["id"], dumps(c)) for i, c in enumerate(legacy.get("candidates", []))],
            )
            conn.executemany(
                f"INSERT INTO observations ({OBS_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?)",
                [
                    (
                        o["id"],
                        o["candidate"],
                        o["index"],
                        o["value"],
                        o.get("seed"),
                        o["timestamp"],
                        dumps(o.get("info", {})),
                    )
                    for o in legacy["observations"]
                ],
            )
            conn.execute("COMMIT")
        finally:
            conn.close()
        with tmp.open("rb") as f:
            os.fsync(f.fileno())
        json_file = path if source is None else source
        kept = json_file.with_name(json_file.name + (".v1.bak" if source is None else ".migrated"))
        if source is None:
            kept.unlink(missing_ok=True)
            os.link(path, kept)  # the JSON stays readable under its new name
            os.replace(tmp, path)
        else:
            os.replace(tmp, path)
            os.replace(source, kept)
        fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)
