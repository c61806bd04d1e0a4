"""What the store's parts (the log, the slots) use of :class:`SelectionStore`.

:class:`~torchrl_aops.workflow.state._log.ObservationLog` and
:class:`~torchrl_aops.workflow.state._reservations.Reservations` are mixins of the store:
the attributes and helpers below are the store's (set by its `__init__` and `_load`, defined
in `store.py`). They are declared here for the type checker only; nothing is set or defined
at run time.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ._records import Observation


class StoreParts:
    """The store's state that its mixins read and write (declarations only)."""

    path: Path
    _mutex: threading.RLock
    _conn: sqlite3.Connection | None
    _next_seed: int
    _candidates: list[dict[str, Any]]
    _observations: list[Observation]  # the whole log, the retracted returns included
    _obs_index: dict[str, int]
    _live: list[Observation]
    _retracted: dict[str, dict[str, Any]]
    _trace: list[dict[str, Any]]
    _traced: set[str]
    _frozen_reservations: list[dict[str, Any]] | None

    if TYPE_CHECKING:

        def _check_open(self) -> sqlite3.Connection: ...

        def _commit(
            self, statements: Sequence[tuple[str, Sequence[Any]]]
        ) -> sqlite3.Cursor | None: ...

        def _set_meta(self, key: str, value: Any) -> tuple[str, Sequence[Any]]: ...

        def index(self, candidate: int | str) -> int: ...
