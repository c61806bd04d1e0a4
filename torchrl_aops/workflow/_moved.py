"""Modules of the workflow wing that moved into its folders (0.2), kept as thin aliases.

`torchrl_aops.workflow.store` is now `torchrl_aops.workflow.state.store`, and the names of
`torchrl_aops.workflow.pipeline` live in `torchrl_aops.workflow.run`. The old module stays,
with no code of its own: a name read from it is the object at its new place (imported on
first use) and warns with a `DeprecationWarning` naming that place. The aliases go in 0.3.
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable, Mapping
from typing import Any

_PACKAGE = __name__.rpartition(".")[0]  # torchrl_aops.workflow


def moved(
    old: str, names: Mapping[str, str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """`__getattr__` and `__dir__` for the old module `old`: each name from its new module.

    Args:
        old: the old module's `__name__`.
        names: each name it exported -> its new module, relative to the workflow wing
            (`"state.store"`), or a whole module path (`"torchrl_aops.selection.posterior"`).

    Examples:
        >>> getattr_, dir_ = moved("torchrl_aops.workflow.store", {"STATE_FILE": "state.store"})
        >>> import warnings
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     getattr_("STATE_FILE")
        'state.db'
        >>> str(caught[0].message).split(";")[0]
        '`torchrl_aops.workflow.store.STATE_FILE` moved to `torchrl_aops.workflow.state.store`'
    """

    def __getattr__(name: str) -> Any:
        if name not in names:
            raise AttributeError(f"module {old!r} has no attribute {name!r}")
        where = names[name]
        new = where if where.startswith("torchrl_aops.") else f"{_PACKAGE}.{where}"
        warnings.warn(
            f"`{old}.{name}` moved to `{new}`; the old path goes in torchrl_aops 0.3 "
            f"(import it from `{new}`).",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(new), name)

    def __dir__() -> list[str]:
        return sorted(names)

    return __getattr__, __dir__
