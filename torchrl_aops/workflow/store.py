"""Deprecated: the selection store moved to :mod:`torchrl_aops.workflow.state.store` (0.2).

Every name of this module is read from its new place, with a `DeprecationWarning`; the
alias goes in 0.3. Import :class:`~torchrl_aops.workflow.state.store.SelectionStore` and
:class:`~torchrl_aops.workflow.state.store.Observation` from `torchrl_aops` or
`torchrl_aops.workflow.state.store`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ._moved import moved

if TYPE_CHECKING:  # for type checkers and IDEs: the names at their new place
    from .state.store import LEGACY_STATE_FILE as LEGACY_STATE_FILE
    from .state.store import STATE_FILE as STATE_FILE
    from .state.store import Observation as Observation
    from .state.store import SelectionStore as SelectionStore
    from .state.store import StateCorruptError as StateCorruptError
    from .state.store import StateLockedError as StateLockedError
    from .state.store import has_run_state as has_run_state
    from .state.store import open_run_store as open_run_store
    from .state.store import read_state as read_state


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

__getattr__, __dir__ = moved(__name__, dict.fromkeys(__all__, "state.store"))
