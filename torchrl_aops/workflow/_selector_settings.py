"""`RunSettings.selector`: the run's selector settings as a checked
:class:`~torchrl_aops.selection.config.SelectorConfig`, their recorded form in the run's
state, and the config read back from it. Imports no torch (the config is torch-free).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from ..errors import SettingError

if TYPE_CHECKING:
    from ..selection.config import SelectorConfig

__all__ = ["as_selector_config", "recorded_selector", "same_selector", "selector_record"]


def as_selector_config(value: Any) -> SelectorConfig:
    """`value` (a :class:`SelectorConfig`, a mapping of its fields, or None: the defaults) as a
    checked `SelectorConfig`, as `RunSettings.selector` takes it.

    Raises:
        SettingError: not a config or mapping, or a field it refuses (naming `selector`).
    """
    from ..selection.config import SelectorConfig  # torch-free; imported where it is used

    if isinstance(value, SelectorConfig):
        return value
    if value is None:
        return SelectorConfig()
    if not isinstance(value, Mapping):
        raise SettingError(
            "selector",
            "Expected `selector` settings to be a SelectorConfig or a mapping of its fields, got "
            f"{type(value).__name__}.",
        )
    try:
        return SelectorConfig.from_dict(dict(value))
    except (TypeError, ValueError) as err:
        raise SettingError("selector", f"Expected `selector` settings: {err}") from None


def selector_record(config: SelectorConfig) -> dict[str, Any]:
    """The recorded form of a run's selector settings: the fields not at their default, as
    plain data (JSON), `seed` left out (the run's own `seed` is recorded)."""
    default = type(config)().to_dict()
    return {
        k: v
        for k, v in config.to_dict().items()
        if k != "seed" and json.dumps(v) != json.dumps(default[k])
    }


def recorded_selector(recorded: Mapping[str, Any] | None, seed: int) -> SelectorConfig:
    """The :class:`SelectorConfig` of a run's recorded selector settings, seeded `seed`."""
    return replace(as_selector_config(recorded), seed=seed)


def same_selector(recorded: Any, mine: SelectorConfig) -> bool:
    """Whether a run's recorded selector settings make the config `mine` (seeds aside)."""
    try:
        theirs = as_selector_config(recorded)
    except SettingError:
        return False
    return replace(theirs, seed=0) == replace(mine, seed=0)
