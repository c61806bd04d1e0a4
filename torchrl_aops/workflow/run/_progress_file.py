"""How far the off-policy estimates training in a run's background process are, on disk.

The child process (`_background.py`) sends every progress bar's state to a
:class:`ProgressFile` (`RunDir.ope_progress_file`, JSON); the run's rollouts bar and the
operators' `status` read it back with :func:`read_progress`. Nothing here imports torch,
so `status` reads it before it builds the selector.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from ..._progress import throttled
from ..files import atomic_write_bytes

__all__ = ["ProgressFile", "read_progress"]


class ProgressFile:
    """A progress sink writing each bar's state to `path` (atomically, at most once a
    second, and at each bar's end)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._write = throttled(self._write_now)

    def __call__(self, state: dict[str, Any]) -> None:
        self._write(state)

    def _write_now(self, state: dict[str, Any]) -> None:
        atomic_write_bytes(self.path, json.dumps({**state, "updated": time.time()}).encode())


def read_progress(path: Path, since: float = 0.0) -> str | None:
    """`"FQE 4 policies training: 35%, about 2 min left"` from a progress file written after
    `since` (`time.time()`), or `None` (none, stale or unreadable)."""
    try:
        state = json.loads(path.read_text())
        done, total = float(state["completed"]), float(state["total"])
        started, updated = float(state["started"]), float(state["updated"])
        what = str(state["description"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if updated < since or total <= 0:
        return None
    share = min(max(done / total, 0.0), 1.0)
    if share <= 0:
        return f"{what}: starting"
    left = (updated - started) * (1 - share) / share
    when = f"{left / 60:.0f} min" if left >= 90 else f"{left:.0f} s"
    return f"{what}: {100 * share:.0f}%, about {when} left"
