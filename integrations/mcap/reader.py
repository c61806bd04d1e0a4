"""MCAP logs in: decoded, aligned on the control clock, out as TorchRL transitions.

:func:`read_mcap` reads one or many MCAP files (paths, globs, directories) with
an :class:`~torchrl_aops.integrations.mcap.spec.McapSpec` and returns a TorchRL
replay buffer holding the keys FQE and the fingerprints read:
`observation`, `action`, `is_init`, `("next", "observation")`,
`("next", "reward")`, `("next", "done")`, `("next", "terminated")`,
`("next", "truncated")` (plus `episode`, `step_count` and `log_time`).

Alignment, per control step `t` (a message of the clock topic, the action topic
by default):

- observation: the latest observation at or before `t`, refused
  (:class:`StaleObservationError`) when older than `max_age`;
- next observation: the latest at or before the next step; for an episode's
  last step, at or before its end marker (or the file's end);
- reward: the reward messages summed over `[t, t_next)`; for the last step
  over `[t, t_end]` (a reward stamped with the end marker belongs to the last
  step); or `reward_fn(obs, action, next_obs)` on the batched tensors;
- episodes: from start/end markers (`terminated` from the end marker; an
  episode cut by a new start or by the file's end is truncated), else one
  truncated episode per file.

Nothing is built until every file has been read and aligned, so an error
leaves no half-written buffer behind.
"""

from __future__ import annotations

import glob
import hashlib
import io
import os
import shutil
import struct
import tempfile
import warnings
from collections import defaultdict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Literal, NoReturn

import numpy as np
import torch

from torchrl_aops._progress import progress_bar
from torchrl_aops.errors import DataError

from ._align import _align, _check_topics
from ._decoders import Decoders
from ._roles import _FileData, _keys_of, _Role, _roles, _time_getter
from .errors import (
    FieldMismatchError,
    McapError,
    NotMcapError,
    TruncatedMcapError,
)
from .spec import McapSpec, _as_spec

__all__ = [
    "TruncatedMcapWarning",
    "dataset_key",
    "expand_paths",
    "read_mcap",
    "read_transitions",
]

MAGIC = b"\x89MCAP0\r\n"
Storage = Literal["auto", "memory", "memmap"]
_MEMMAP_BYTES = 256 * 2**20
_SCHEMA, _CHANNEL, _MESSAGE = (
    0x03,
    0x04,
    0x05,
)  # MCAP opcodes  # "auto" memmaps datasets larger than this


class TruncatedMcapWarning(UserWarning):
    """A file stopped before its summary; what was readable was used."""


# ----------------------------------------------------------------- file lists


def expand_paths(source: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """The MCAP files named by a path, a glob, a directory (recursive `*.mcap`) or a list of them.

    Raises:
        McapError: a name matches no file.

    Examples:
        >>> expand_paths([])  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        McapError: Expected MCAP files, got an empty list.
    """
    items = [source] if isinstance(source, (str, os.PathLike)) else list(source)
    if not items:
        raise McapError("Expected MCAP files, got an empty list.")
    out: list[Path] = []
    for item in items:
        text = os.path.expanduser(str(item))
        path = Path(text)
        if path.is_dir():
            found = sorted(p for p in path.rglob("*.mcap") if p.is_file())
            if not found:
                raise McapError(f"Expected .mcap files in directory {text!r}; found none.")
            out.extend(found)
        elif path.is_file():
            out.append(path)
        elif glob.has_magic(text):
            found = sorted(Path(p) for p in glob.glob(text, recursive=True) if Path(p).is_file())
            if not found:
                raise McapError(f"Expected the glob {text!r} to match MCAP files; it matches none.")
            out.extend(found)
        else:
            raise McapError(
                f"Expected an MCAP file, directory or glob, got {text!r}: no such file."
            )
    return list(dict.fromkeys(p.absolute() for p in out))


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dataset_key(
    source: str | os.PathLike | Iterable[str | os.PathLike],
    spec: McapSpec | Any,
    *,
    reward_fn: Callable | None = None,
    strict: bool = False,
) -> str:
    """Cache key of a dataset: a hash of the files' contents and the spec, not of their paths.

    Renaming or moving the files keeps the key; changing a byte or the spec changes it.
    """
    spec = _as_spec(spec)
    h = hashlib.sha256()
    for path in expand_paths(source):
        h.update(_file_digest(path).encode())
    h.update(spec.fingerprint().encode())
    if reward_fn is not None:
        name = getattr(reward_fn, "__qualname__", repr(reward_fn))
        h.update(f"{getattr(reward_fn, '__module__', '')}.{name}".encode())
    h.update(b"strict" if strict else b"")
    return "mcap-" + h.hexdigest()[:24]


# -------------------------------------------------------------------- reading


class _FileScanner:
    """One pass over one MCAP file, collecting what each role of the spec reads.

    :meth:`scan` reads the records in file order (chunks are decompressed by
    the library and walked here, so records of topics the spec does not read
    are only counted), hands every message of a role's topic to that topic's
    handler (decode, timestamp, fields: all or nothing per message), and ends
    in a :class:`_FileData`, or in the error or warning a damaged file calls for.
    """

    def __init__(
        self,
        path: Path,
        spec: McapSpec,
        decoders: Decoders,
        *,
        strict: bool,
        advance: Callable[[int], None],
    ) -> None:
        self.path, self.spath, self.spec = path, str(path), spec
        self.decoders, self.strict, self.advance = decoders, strict, advance
        self.roles = _roles(spec)
        self.by_topic: dict[str, list[_Role]] = defaultdict(list)
        for role in self.roles:
            self.by_topic[role.topic].append(role)
        self.use_publish = spec.timestamp == "publish_time"
        self.stamp = _time_getter(spec)
        self.schemas: dict[int, Any] = {}
        self.channel_topic: dict[int, str] = {}
        self.counts: dict[int, int] = defaultdict(int)
        self.handlers: dict[int, Callable[[bytes, int, int], None]] = {}
        self.last: int | None = None  # the latest log time read
        self.end: int | None = None  # ... or announced by a chunk
        self.pos = 0  # bytes reported to `advance`

    # ------------------------------------------------------------------ the file
    def scan(self) -> _FileData:
        """Read the whole file; its roles' values, the topics' counts and its times."""
        with self.path.open("rb") as f:
            head = f.read(len(MAGIC))
            if head != MAGIC:
                raise NotMcapError(
                    f"not an MCAP file (it starts with {head[:8]!r}, expected the MCAP magic "
                    f"{MAGIC!r}).",
                    path=self.spath,
                )
            f.seek(0)
            truncated_at = self._read_records(f)
            self.advance(max(0, self.path.stat().st_size - self.pos))
        topic_counts: dict[str, int] = defaultdict(int)
        for cid, topic in self.channel_topic.items():
            topic_counts[topic] += self.counts.get(cid, 0)
        roles = {r.name: r for r in self.roles}
        return _FileData(
            self.path, roles, dict(topic_counts), truncated_at, self.last, end_time=self.end
        )

    def _read_records(self, f: Any) -> int | None:
        """Dispatch every record; the byte offset where a damaged file stops, else None."""
        from mcap.exceptions import McapError as LibMcapError
        from mcap.records import Channel, Chunk, Footer, Message, Schema
        from mcap.stream_reader import StreamReader

        reader = StreamReader(f, record_size_limit=None, emit_chunks=True)
        done = False
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    self.on_chunk(record)
                elif isinstance(record, Message):
                    self.on_message(
                        record.channel_id, record.data, record.log_time, record.publish_time
                    )
                elif isinstance(record, Channel):
                    self.on_channel(record)
                elif isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Footer):
                    done = True
                new = f.tell()
                if new != self.pos:
                    self.advance(new - self.pos)
                    self.pos = new
        except McapError:
            raise
        except (LibMcapError, struct.error, EOFError, ValueError, OSError) as err:
            if done:
                raise McapError(f"unreadable after its footer: {err}", path=self.spath) from err
            return self._truncated(f.tell(), err)
        if not done and self.strict:
            raise TruncatedMcapError(
                f"the recording stops at byte {f.tell()} without its footer.",
                path=self.spath,
                offset=f.tell(),
                last_log_time=self.last,
            )
        return None

    def _truncated(self, offset: int, err: BaseException) -> int:
        """A file that stops before its summary: refused when strict, else a warning."""
        last = (
            "before any message was read"
            if self.last is None
            else f"after a message at log_time {self.last}"
        )
        if self.strict:
            raise TruncatedMcapError(
                f"the recording stops at byte {offset} before its summary, {last}; pass "
                "strict=False (no --strict) to use what is readable.",
                path=self.spath,
                offset=offset,
                last_log_time=self.last,
            ) from err
        warnings.warn(
            TruncatedMcapWarning(
                f"MCAP file {self.spath!r} stops at byte {offset} before its summary, {last}; "
                "read the messages before it and ignored the rest (strict=True refuses such "
                "files)."
            ),
            stacklevel=6,  # the caller of read_mcap / read_transitions
        )
        return offset

    # ------------------------------------------------------------------ records
    def on_message(self, cid: int, data: bytes, log_time: int, publish_time: int) -> None:
        self.counts[cid] += 1
        handler = self.handlers.get(cid)
        if handler is not None:
            handler(data, log_time, publish_time)
        if self.last is None or log_time > self.last:
            self.last = log_time
        if self.end is None or log_time > self.end:
            self.end = log_time

    def on_channel(self, record: Any) -> None:
        self.channel_topic[record.id] = record.topic
        if record.topic in self.by_topic and record.id not in self.handlers:
            self.handlers[record.id] = self._make_handler(record)

    def on_chunk(self, chunk: Any) -> None:
        """The records of one chunk; messages of topics no role reads are only counted."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema
        from mcap.stream_reader import get_chunk_data_stream

        stream, size = get_chunk_data_stream(chunk)
        buf = stream.read(size)
        unpack = struct.unpack_from
        handlers, counts = self.handlers, self.counts
        i = 0
        while i < size:
            opcode, length = unpack("<BQ", buf, i)
            body = i + 9
            if opcode == _MESSAGE:
                cid, _seq, log_time, publish_time = unpack("<HIQQ", buf, body)
                if cid in handlers:
                    self.on_message(cid, buf[body + 22 : body + length], log_time, publish_time)
                else:
                    counts[cid] += 1
            elif opcode == _CHANNEL:
                self.on_channel(Channel.read(ReadDataStream(io.BytesIO(buf[body : body + length]))))
            elif opcode == _SCHEMA:
                record = Schema.read(ReadDataStream(io.BytesIO(buf[body : body + length])))
                self.schemas[record.id] = record
            i = body + length
        if chunk.message_end_time and (self.end is None or chunk.message_end_time > self.end):
            self.end = chunk.message_end_time
            self.last = max(self.last or 0, chunk.message_end_time)

    # ------------------------------------------------------------------ messages
    def _make_handler(self, channel: Any) -> Callable[[bytes, int, int], None]:
        """`handle(data, log_time, publish_time)` for the messages of one channel.

        A closure over locals: it runs once per message read, the hot path of a scan.
        """
        decode = self.decoders.for_channel(channel, self.schemas.get(channel.schema_id), self.spath)
        roles = self.by_topic[channel.topic]
        pairs = [
            (get, out)
            for role in roles
            for (_, get), out in zip(role.getters, role.values, strict=True)
        ]
        time_lists = [role.times for role in roles]
        stamp, use_publish = self.stamp, self.use_publish
        lenient = channel.topic == self.spec.episodes  # markers without a header: log time
        explain = self._explain

        def handle(data: bytes, log_time: int, publish_time: int) -> None:
            # All-or-nothing per message: values are appended only once all are read.
            try:
                msg = decode(data)
                if stamp is None:
                    t = publish_time if use_publish else log_time
                else:
                    try:
                        t = stamp(None, msg)
                    except (KeyError, IndexError, TypeError, AttributeError, ValueError):
                        if not lenient:
                            raise
                        t = log_time
                values = [get(msg) for get, _ in pairs]
            except Exception as err:
                explain(channel, decode, data, log_time, err)
            for (_, out), v in zip(pairs, values, strict=True):
                out.append(v)
            for times in time_lists:
                times.append(t)

        return handle

    def _explain(
        self, channel: Any, decode: Callable, data: bytes, log_time: int, err: BaseException
    ) -> NoReturn:
        """The slow path of a message that failed: say exactly what is wrong with it."""
        topic, spath = channel.topic, self.spath
        try:
            msg = decode(data)
        except Exception as derr:  # a decoder's own error type
            raise FieldMismatchError(
                f"could not decode the message with encoding {channel.message_encoding!r}: {derr}",
                path=spath,
                topic=topic,
                log_time=log_time,
            ) from derr
        if self.stamp is not None:
            try:
                self.stamp(None, msg)
            except (KeyError, IndexError, TypeError, AttributeError, ValueError):
                where = "header.stamp" if self.spec.timestamp == "header" else "field"
                raise FieldMismatchError(
                    f"expected a timestamp at {self.spec.timestamp!r} ({where}), the message "
                    f"has keys {_keys_of(msg)}; use timestamp = 'log_time' or fix the field path.",
                    path=spath,
                    topic=topic,
                    log_time=log_time,
                ) from None
        for role in self.by_topic[topic]:
            for name, get in role.getters:
                try:
                    get(msg)
                except (KeyError, IndexError, TypeError, AttributeError, ValueError):
                    raise FieldMismatchError(
                        f"expected a field {name!r} ({role.name}) in the message, it has "
                        f"keys {_keys_of(msg)}; fix `{role.name}.field` in the spec.",
                        path=spath,
                        topic=topic,
                        log_time=log_time,
                    ) from None
        raise err


# ------------------------------------------------------------------------ API


def read_transitions(
    source: str | os.PathLike | Iterable[str | os.PathLike],
    spec: McapSpec | Any,
    *,
    reward_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    strict: bool = False,
    progress: bool = False,
) -> Any:
    """Read MCAP files into one TensorDict of transitions, `batch_size=(N,)`.

    Args:
        source: a file, a glob, a directory (its `*.mcap`, recursively) or a list of them.
        spec: an :class:`McapSpec`, its dict form, or a TOML file path.

    Keyword Args:
        reward_fn: `reward_fn(obs, action, next_obs) -> (N,)` on batched
            tensors of one file; used when the spec has no `[reward]`.
        strict: refuse a truncated file (:class:`TruncatedMcapError`) instead of
            reading what is readable (with a :class:`TruncatedMcapWarning`).
        progress: show a progress bar (rich) over the bytes read.

    Returns:
        A TensorDict with `observation` `(N, obs_dim)`, `action` `(N, act_dim)`,
        `is_init`, `step_count`, `episode`, `log_time` `(N, 1)` and under
        `"next"`: `observation`, `reward` `(N, 1)`, `done`, `terminated`, `truncated` `(N, 1)`.

    Raises:
        McapError: (a subclass of `ValueError`) naming the file, topic and log_time.
    """
    from tensordict import TensorDict

    spec = _as_spec(spec)
    paths = expand_paths(source)
    decoders = Decoders()
    files: list[dict[str, np.ndarray]] = []
    total = sum(p.stat().st_size for p in paths)
    with progress_bar(progress, total, "reading MCAP", columns="bytes") as advance:
        for path in paths:
            advance(0, f"reading {path.name}")
            data = _FileScanner(path, spec, decoders, strict=strict, advance=advance).scan()
            _check_topics(data, spec)
            files.append(_align(data, spec, reward_fn))
    cat = {k: np.concatenate([f[k] for f in files]) for k in files[0]}
    lengths = cat.pop("episode_len")
    episode = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    n = len(episode)
    dims = {cat["observation"].shape[1], cat["next_observation"].shape[1]}
    if len({f["observation"].shape[1] for f in files}) > 1 or len(dims) > 1:
        raise FieldMismatchError(
            f"expected every file to give observations of one size, got sizes "
            f"{sorted({f['observation'].shape[1] for f in files})}.",
            topic=spec.observation.topic,
        )

    def col(name: str) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(cat[name])).reshape(n, 1)

    term, trunc = col("terminated"), col("truncated")
    return TensorDict(
        {
            "observation": torch.from_numpy(np.ascontiguousarray(cat["observation"])),
            "action": torch.from_numpy(np.ascontiguousarray(cat["action"])),
            "is_init": col("is_init"),
            "step_count": col("step_count"),
            "episode": torch.from_numpy(episode).reshape(n, 1),
            "log_time": col("log_time"),
            "next": {
                "observation": torch.from_numpy(np.ascontiguousarray(cat["next_observation"])),
                "reward": col("reward"),
                "done": term | trunc,
                "terminated": term,
                "truncated": trunc,
            },
        },
        batch_size=[n],
    )


def read_mcap(
    source: str | os.PathLike | Iterable[str | os.PathLike],
    spec: McapSpec | Any,
    *,
    reward_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    strict: bool = False,
    progress: bool = False,
    storage: Storage = "auto",
    scratch_dir: str | os.PathLike | None = None,
) -> Any:
    """Read MCAP files into a TorchRL replay buffer of transitions (see :func:`read_transitions`).

    Keyword Args:
        reward_fn: see :func:`read_transitions`.
        strict: refuse truncated files.
        progress: show a progress bar.
        storage: `"memory"` (`LazyTensorStorage`), `"memmap"`
            (`LazyMemmapStorage`, for logs larger than memory) or `"auto"`
            (memmap above 256 MiB of transitions).
        scratch_dir: directory of the memmap storage (a new temporary directory if `None`).

    Returns:
        A `torchrl.data.ReplayBuffer` holding every transition, in file and time order.

    Raises:
        McapError: bad input; no buffer or scratch directory is left behind.
    """
    from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer

    if storage not in ("auto", "memory", "memmap"):
        raise DataError(f"Expected `storage` in ('auto', 'memory', 'memmap'), got {storage!r}.")
    td = read_transitions(source, spec, reward_fn=reward_fn, strict=strict, progress=progress)
    n = td.shape[0]
    nbytes = sum(v.numel() * v.element_size() for v in td.values(True, True))
    use_memmap = storage == "memmap" or (storage == "auto" and nbytes > _MEMMAP_BYTES)
    if not use_memmap:
        rb = ReplayBuffer(storage=LazyTensorStorage(n))
        rb.extend(td)
        return rb
    made = scratch_dir is None
    directory = Path(tempfile.mkdtemp(prefix="aops-mcap-") if scratch_dir is None else scratch_dir)
    try:
        rb = ReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=directory))
        rb.extend(td)
    except BaseException:
        if made:
            shutil.rmtree(directory, ignore_errors=True)
        raise
    return rb
