"""What one scan of an MCAP file collects: each role's topic, getters and values, per file.

Private helpers of :mod:`torchrl_aops.integrations.mcap.reader`: the roles a spec
reads (observation, action, clock, reward, episodes), the getters of their fields
and timestamps, and :class:`_FileData`, what the scanner hands to the alignment.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ._decoders import make_getter, stamp_ns
from .spec import FieldSpec, McapSpec


@dataclass
class _Role:
    """What one role (observation, action, ...) collects from its topic."""

    name: str
    topic: str
    getters: list[tuple[str, Callable[[Any], Any]]]
    times: list[int] = field(default_factory=list)
    values: list[list[Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.values = [[] for _ in self.getters]


@dataclass
class _FileData:
    path: Path
    roles: dict[str, _Role]
    topic_counts: dict[str, int]
    truncated_at: int | None = None
    last_log_time: int | None = None
    end_time: int | None = None


def _roles(spec: McapSpec) -> list[_Role]:
    def fields(fs: FieldSpec) -> list[tuple[str, Callable[[Any], Any]]]:
        return [(f, make_getter(f)) for f in fs.field]

    roles = [
        _Role("observation", spec.observation.topic, fields(spec.observation)),
        _Role("action", spec.action.topic, fields(spec.action)),
    ]
    if spec.clock_topic != spec.action.topic:
        roles.append(_Role("clock", spec.clock_topic, []))
    if spec.reward is not None:
        roles.append(_Role("reward", spec.reward.topic, fields(spec.reward)))
    if spec.episodes is not None:
        roles.append(
            _Role(
                "episodes",
                spec.episodes,
                [
                    (spec.event_field, make_getter(spec.event_field)),
                    (spec.terminated_field, _default_getter(spec.terminated_field, False)),
                ],
            )
        )
    return roles


def _default_getter(path: str, default: Any) -> Callable[[Any], Any]:
    get = make_getter(path)

    def getter(msg: Any) -> Any:
        try:
            return get(msg)
        except (KeyError, IndexError, TypeError, AttributeError):
            return default

    return getter


def _time_getter(spec: McapSpec) -> Callable[[Any, Any], int] | None:
    """`(record, decoded) -> ns` for header/field stamps; `None` for log/publish time."""
    if spec.timestamp in ("log_time", "publish_time"):
        return None
    get = make_getter("header.stamp" if spec.timestamp == "header" else spec.timestamp)

    def stamp(_record: Any, msg: Any) -> int:
        return stamp_ns(get(msg))

    return stamp


def _keys_of(msg: Any) -> str:
    if isinstance(msg, dict):
        return str(sorted(msg))
    names = getattr(getattr(msg, "DESCRIPTOR", None), "fields_by_name", None)
    if names is not None:
        return str(sorted(names))
    return type(msg).__name__
