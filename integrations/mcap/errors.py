"""Errors of the MCAP adapter: one base class naming the file, the topic and the log time."""

from __future__ import annotations

from pathlib import Path

from torchrl_aops.errors import DataError

__all__ = [
    "EmptyEpisodeError",
    "FieldMismatchError",
    "McapError",
    "NotMcapError",
    "StaleObservationError",
    "TopicMissingError",
    "TruncatedMcapError",
]


class McapError(DataError):
    """Bad MCAP input; the message names the file, the topic and the log time when known.

    Attributes:
        path: the MCAP file, or `None`.
        topic: the topic concerned, or `None`.
        log_time: the log time (ns) concerned, or `None`.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | Path | None = None,
        topic: str | None = None,
        log_time: int | None = None,
    ) -> None:
        where = []
        if path is not None:
            where.append(f"file {str(path)!r}")
        if topic is not None:
            where.append(f"topic {topic!r}")
        if log_time is not None:
            where.append(f"log_time {int(log_time)}")
        super().__init__((f"{', '.join(where)}: " if where else "") + message)
        self.path = None if path is None else Path(path)
        self.topic = topic
        self.log_time = None if log_time is None else int(log_time)


class NotMcapError(McapError):
    """The file is not an MCAP file (bad magic)."""


class TruncatedMcapError(McapError):
    """The recording stops before its summary (a recording cut off); raised with `strict=True`.

    Attributes:
        last_log_time: log time of the last message read, or `None` if none was.
        offset: byte offset where reading stopped.
    """

    def __init__(self, message: str, *, offset: int, last_log_time: int | None, **kw) -> None:
        super().__init__(message, **kw)
        self.offset = int(offset)
        self.last_log_time = last_log_time


class TopicMissingError(McapError):
    """A topic of the spec is not in the file.

    Attributes:
        topics: `{topic: message count}` of the file.
    """

    def __init__(self, message: str, *, topics: dict[str, int], **kw) -> None:
        super().__init__(message, **kw)
        self.topics = dict(topics)


class FieldMismatchError(McapError):
    """A message does not hold the field of the spec, or it is not numeric, or changes size."""


class StaleObservationError(McapError):
    """The latest observation before an action is older than the spec's `max_age`."""


class EmptyEpisodeError(McapError):
    """An episode (between its start and end markers) holds no action."""
