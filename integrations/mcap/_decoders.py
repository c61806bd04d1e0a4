"""Message decoders by channel encoding: JSON built in, protobuf and ROS 2 when installed."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from .errors import FieldMismatchError

Decoder = Callable[[bytes], Any]


def _optional_factories() -> list[Any]:
    factories = []
    try:  # pip install torchrl_aops[mcap-protobuf]
        from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory

        factories.append(ProtobufFactory())
    except ImportError:
        pass
    try:  # pip install torchrl_aops[mcap-ros2]
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        factories.append(Ros2Factory())
    except ImportError:
        pass
    return factories


class Decoders:
    """Decoder per channel, built once per channel from its encoding and schema."""

    def __init__(self) -> None:
        self._factories: list[Any] | None = None

    def for_channel(self, channel: Any, schema: Any, path: str) -> Decoder:
        encoding = channel.message_encoding
        if encoding == "json":
            return json.loads
        if self._factories is None:
            self._factories = _optional_factories()
        for factory in self._factories:
            decoder = factory.decoder_for(encoding, schema)
            if decoder is not None:
                return decoder
        extra = {"protobuf": "mcap-protobuf", "ros2": "mcap-ros2", "cdr": "mcap-ros2"}.get(encoding)
        hint = (
            f" Install it with `pip install torchrl_aops[{extra}]`."
            if extra
            else " Supported: json (built in), protobuf, ros2."
        )
        raise FieldMismatchError(
            f"no decoder for message encoding {encoding!r}"
            + (
                f" with schema {schema.name!r}"
                if schema is not None
                else " (channel without schema)"
            )
            + "."
            + hint,
            path=path,
            topic=channel.topic,
        )


def _step(obj: Any, part: str) -> Any:
    if isinstance(obj, dict):
        return obj[part]
    if isinstance(obj, (list, tuple)):
        return obj[int(part)]
    try:
        return getattr(obj, part)
    except AttributeError:
        raise KeyError(part) from None


def make_getter(path: str) -> Callable[[Any], Any]:
    """A fast accessor of a dotted field path (`"a.b.0"`) into a decoded message."""
    parts = path.split(".")
    if len(parts) == 1:
        (p,) = parts

        def get1(msg: Any) -> Any:
            try:
                return msg[p]
            except (TypeError, KeyError, IndexError):
                return _step(msg, p)

        return get1
    if len(parts) == 2:
        p, q = parts

        def get2(msg: Any) -> Any:
            try:
                return msg[p][q]
            except (TypeError, KeyError, IndexError):
                return _step(_step(msg, p), q)

        return get2

    def get(msg: Any) -> Any:
        for part in parts:
            msg = _step(msg, part)
        return msg

    return get


def stamp_ns(value: Any) -> int:
    """Nanoseconds from an int (ns), a float (s), or a stamp `{sec, nanosec}` / `{sec, nsec}`."""
    if isinstance(value, bool):
        raise TypeError("bool")
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return int(round(value * 1e9))
    get = value.get if isinstance(value, dict) else lambda k, d=None: getattr(value, k, d)
    sec = get("sec", None)
    if sec is None:
        sec = get("seconds", None)
    nsec = get("nanosec", None)
    if nsec is None:
        nsec = get("nsec", None)
    if nsec is None:
        nsec = get("nanos", 0)
    if sec is None:
        raise TypeError("stamp without sec")
    return int(sec) * 1_000_000_000 + int(nsec)
