"""The declared mapping from MCAP topics to transitions: :class:`McapSpec`.

A spec names, for the observation, the action, the reward and the episode
markers, a topic and a field path into the decoded message; which timestamp
orders messages; the control clock; and the maximum age of an observation.
It is usually written as a TOML file::

    [observation]
    topic = "/robot/state"
    field = "position"        # dotted path; a list of fields is concatenated
    [action]
    topic = "/robot/command"
    field = "effort"
    [reward]                  # optional when a reward_fn is given
    topic = "/rl/reward"
    field = "value"
    [episodes]                # optional: else one truncated episode per file
    topic = "/rl/episode"     # messages {"event": "start" | "end", "terminated": bool}

    # optional, with their defaults:
    timestamp = "log_time"    # or "publish_time", or "header" (= header.stamp), or a field path
    clock = "action"          # the topic whose messages are the control steps
    max_age = 0.5             # seconds; an older observation is refused (none: no limit)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchrl_aops.errors import ArgumentTypeError, DataError

__all__ = ["FieldSpec", "McapSpec"]

_DTYPES = ("float32", "float64", "int64", "int32", "bool", "uint8")


def _fields(value: Any, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if (
        not isinstance(value, (list, tuple))
        or not value
        or not all(isinstance(v, str) and v.strip() for v in value)
    ):
        raise DataError(
            f"Expected `{where}.field` to be a dotted field path or a non-empty list of them, "
            f"got {value!r}."
        )
    return tuple(v.strip() for v in value)


@dataclass(frozen=True)
class FieldSpec:
    """A topic and the field(s) read from its messages.

    Attributes:
        topic: the MCAP topic.
        field: dotted field paths (`"pose.position"`, list items as `"joints.0"`);
            several are concatenated, in order, into one vector.
        dtype: dtype of the tensor (`"float32"` by default).
    """

    topic: str
    field: tuple[str, ...] = ("data",)
    dtype: str = "float32"

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str) -> FieldSpec:
        """Build from a TOML table such as `{"topic": "/a", "field": "x"}`."""
        if not isinstance(data, Mapping):
            raise DataError(f"Expected `{where}` to be a table, got {type(data).__name__}.")
        unknown = sorted(set(data) - {"topic", "field", "dtype"})
        if unknown:
            raise DataError(
                f"Unknown key(s) {unknown} in `{where}`; expected 'topic', 'field', 'dtype'."
            )
        topic = data.get("topic")
        if not isinstance(topic, str) or not topic:
            raise DataError(f"Expected `{where}.topic` to be a topic name, got {topic!r}.")
        dtype = data.get("dtype", "float32")
        if dtype not in _DTYPES:
            raise DataError(f"Expected `{where}.dtype` in {_DTYPES}, got {dtype!r}.")
        return cls(topic, _fields(data.get("field", "data"), where), dtype)

    def to_dict(self) -> dict[str, Any]:
        """The TOML table of this field."""
        return {"topic": self.topic, "field": list(self.field), "dtype": self.dtype}


@dataclass(frozen=True)
class McapSpec:
    """How to read transitions out of MCAP logs.

    Attributes:
        observation: topic and field(s) of the observation.
        action: topic and field(s) of the action.
        reward: topic and field of the reward, or `None` (then a `reward_fn`
            must be given to the reader).
        episodes: topic of the episode markers (messages
            `{"event": "start" | "end", "terminated": bool}`), or `None`: each
            file is one truncated episode.
        timestamp: which time orders messages: `"log_time"`, `"publish_time"`,
            `"header"` (the message's `header.stamp`, ROS style `{sec, nanosec}`)
            or a dotted field path holding nanoseconds or a stamp.
        clock: the topic whose messages are the control steps (`None`: the action topic).
        max_age: largest allowed age in seconds of the observation used for an
            action (`None`: no limit).
        event_field: field of the episode marker holding `"start"`/`"end"`.
        terminated_field: field of the end marker holding the termination flag.

    Examples:
        >>> spec = McapSpec.from_dict({
        ...     "observation": {"topic": "/robot/state", "field": "position"},
        ...     "action": {"topic": "/robot/command", "field": "effort"},
        ... })
        >>> spec.clock_topic, spec.max_age
        ('/robot/command', None)
    """

    observation: FieldSpec
    action: FieldSpec
    reward: FieldSpec | None = None
    episodes: str | None = None
    timestamp: str = "log_time"
    clock: str | None = None
    max_age: float | None = None
    event_field: str = "event"
    terminated_field: str = "terminated"

    def __post_init__(self) -> None:
        if self.max_age is not None:
            age = self.max_age
            if isinstance(age, bool) or not isinstance(age, (int, float)) or not age > 0:
                raise DataError(
                    f"Expected `max_age` to be a positive number of seconds, got {age!r}."
                )
            if not math.isfinite(float(age)):
                object.__setattr__(self, "max_age", None)
        if not isinstance(self.timestamp, str) or not self.timestamp:
            raise DataError(
                "Expected `timestamp` to be 'log_time', 'publish_time', 'header' or a field path, "
                f"got {self.timestamp!r}."
            )

    @property
    def clock_topic(self) -> str:
        """The topic of the control steps (the action topic unless `clock` names another)."""
        return self.clock or self.action.topic

    @property
    def topics(self) -> tuple[str, ...]:
        """Every topic the spec reads, without repeats."""
        names = [self.observation.topic, self.action.topic, self.clock_topic]
        if self.reward is not None:
            names.append(self.reward.topic)
        if self.episodes is not None:
            names.append(self.episodes)
        return tuple(dict.fromkeys(names))

    # ---------------------------------------------------------------- loading

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> McapSpec:
        """Build a spec from the TOML structure (see the module docstring).

        Raises:
            ValueError: a missing table, an unknown key or a bad value, named.
        """
        if not isinstance(data, Mapping):
            raise DataError(f"Expected the spec to be a table, got {type(data).__name__}.")
        known = {
            "observation",
            "action",
            "reward",
            "episodes",
            "timestamp",
            "clock",
            "max_age",
        }
        unknown = sorted(set(data) - known)
        if unknown:
            raise DataError(f"Unknown key(s) {unknown} in the MCAP spec; expected {sorted(known)}.")
        for name in ("observation", "action"):
            if name not in data:
                raise DataError(f"Expected an `[{name}]` table in the MCAP spec; it is missing.")
        episodes = data.get("episodes")
        event_field, terminated_field, ep_topic = "event", "terminated", None
        if episodes is not None:
            if not isinstance(episodes, Mapping) or not isinstance(episodes.get("topic"), str):
                raise DataError(
                    f"Expected `[episodes]` to be a table with a `topic`, got {episodes!r}."
                )
            bad = sorted(set(episodes) - {"topic", "event_field", "terminated_field"})
            if bad:
                raise DataError(
                    f"Unknown key(s) {bad} in `episodes`; expected 'topic', 'event_field', "
                    "'terminated_field'."
                )
            ep_topic = episodes["topic"]
            event_field = str(episodes.get("event_field", "event"))
            terminated_field = str(episodes.get("terminated_field", "terminated"))
        clock = data.get("clock")
        if clock is not None and not isinstance(clock, str):
            raise DataError(f"Expected `clock` to be a topic name, got {clock!r}.")
        if clock in ("action", "observation"):
            clock = data[clock]["topic"] if isinstance(data[clock], Mapping) else None
        return cls(
            observation=FieldSpec.from_dict(data["observation"], "observation"),
            action=FieldSpec.from_dict(data["action"], "action"),
            reward=None
            if data.get("reward") is None
            else FieldSpec.from_dict(data["reward"], "reward"),
            episodes=ep_topic,
            timestamp=data.get("timestamp", "log_time"),
            clock=clock,
            max_age=data.get("max_age"),
            event_field=event_field,
            terminated_field=terminated_field,
        )

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> McapSpec:
        """Read a spec from a TOML file (see the module docstring for the format).

        Raises:
            ValueError: the file is missing, is not TOML, or is not a valid spec.
        """
        file = Path(path).expanduser()
        if not file.is_file():
            raise DataError(
                f"Expected the MCAP spec (--mcap-spec) {str(file)!r} to be a TOML file; no such "
                "file. Check the path (see docs/mcap.md for the format)."
            )
        try:
            data = tomllib.loads(file.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as err:
            raise DataError(f"MCAP spec {str(file)!r} is not valid TOML: {err}.") from err
        try:
            return cls.from_dict(data)
        except ValueError as err:
            raise DataError(f"MCAP spec {str(file)!r}: {err}") from None

    def to_dict(self) -> dict[str, Any]:
        """The TOML structure of this spec (what :meth:`from_dict` reads)."""
        out: dict[str, Any] = {
            "observation": self.observation.to_dict(),
            "action": self.action.to_dict(),
            "timestamp": self.timestamp,
        }
        if self.reward is not None:
            out["reward"] = self.reward.to_dict()
        if self.episodes is not None:
            out["episodes"] = {
                "topic": self.episodes,
                "event_field": self.event_field,
                "terminated_field": self.terminated_field,
            }
        if self.clock is not None:
            out["clock"] = self.clock
        if self.max_age is not None:
            out["max_age"] = float(self.max_age)
        return out

    def to_toml(self) -> str:
        """The TOML text of this spec (what :meth:`from_toml` reads).

        Examples:
            >>> spec = McapSpec(FieldSpec("/s", ("x",)), FieldSpec("/c", ("u",)), max_age=0.1)
            >>> McapSpec.from_dict(__import__("tomllib").loads(spec.to_toml())) == spec
            True
        """
        lines = []
        tables = self.to_dict()
        for key, value in tables.items():
            if not isinstance(value, dict):
                lines.append(f"{key} = {json.dumps(value)}")
        for key, value in tables.items():
            if isinstance(value, dict):
                lines.append(f"\n[{key}]")
                lines.extend(f"{k} = {json.dumps(v)}" for k, v in value.items())
        return "\n".join(lines) + "\n"

    def fingerprint(self) -> str:
        """A hash of the spec's content (part of a dataset's cache key)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()


def _as_spec(spec: McapSpec | Mapping[str, Any] | str | os.PathLike | Sequence) -> McapSpec:
    if isinstance(spec, McapSpec):
        return spec
    if isinstance(spec, Mapping):
        return McapSpec.from_dict(spec)
    if isinstance(spec, (str, os.PathLike)):
        return McapSpec.from_toml(spec)
    raise ArgumentTypeError(
        f"Expected `spec` to be an McapSpec, a dict or a TOML file path, got {type(spec).__name__}."
    )
