"""Selection state that survives crashes: an atomically rewritten JSON file.

Online episodes are the expensive part of A-OPS, so not one return may be lost
or counted twice when a run is killed. :class:`SelectionStore` keeps the whole
selection state in one human-readable JSON file:

- the candidates (ids, paths, OPE values and their standard errors),
- the optional `(K, K)` policy distances,
- the configuration (hyper-parameters, selector keyword arguments),
- the observation log: every episodic return with its candidate, episode
  seed, UTC timestamp and a unique observation id.

The selector's own snapshot is a separate file (`selector.pt`, see
:mod:`torchrl_aops.workflow.pipeline`). The file is rewritten after every change
through :func:`torchrl_aops.workflow.files.atomic_write_bytes`, so a reader sees
either the old or the new state, never a torn one. The
observation log is the source of truth: a selector is rebuilt by replaying it
(:meth:`SelectionStore.replay`), and an observation id recorded twice (a
worker retrying after a crash) is stored once.

One process at a time owns a state file: the store holds an exclusive
`fcntl.flock` on `<file>.lock` for its whole life and a second process gets a
:class:`StateLockedError` naming the file and the PID holding it. The kernel
drops the lock when the holder dies, even by `SIGKILL`. `flock` is advisory
and may not work across machines on network file systems.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import socket
import threading
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .files import atomic_write_text

__all__ = ["Observation", "SelectionStore", "StateCorruptError", "StateLockedError"]

FORMAT = "torchrl_aops.selection_state"
FORMAT_VERSION = 1


class StateLockedError(RuntimeError):
    """Another process holds the state file.

    Attributes:
        path: the state file.
        pid: PID recorded by the holder, or `None` if none was recorded.
    """

    def __init__(self, path: Path, pid: int | None, holder: str = "") -> None:
        who = (
            f"process {pid}" + (f" ({holder})" if holder else "")
            if pid is not None
            else "another process"
        )
        super().__init__(
            f"Selection state {path} is locked by {who}. Stop that run, or use another state "
            "file; two runs on one state would record the same episodes twice."
        )
        self.path = path
        self.pid = pid


class StateCorruptError(ValueError):
    """The state file exists but is not a readable selection state."""


@dataclass(frozen=True)
class Observation:
    """One observed episodic return.

    Attributes:
        id: unique observation id (a uuid4 hex unless given).
        candidate: id of the candidate that ran the episode.
        index: index of that candidate in the store.
        value: the return fed to the selector (discounted episodic return).
        seed: episode seed, or `None` if unknown.
        timestamp: ISO 8601 UTC time the observation was recorded.
        info: extra JSON-compatible details (undiscounted return, length, ...).
    """

    id: str
    candidate: str
    index: int
    value: float
    seed: int | None
    timestamp: str
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible record."""
        return asdict(self)


def _now() -> str:
    return datetime.now(UTC).isoformat()


def _encode(value: Any) -> Any:
    """Make tensors, arrays and numpy scalars JSON-compatible (reversible by `_decode`)."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu()
        return {
            "__tensor__": t.tolist(),
            "dtype": str(t.dtype).removeprefix("torch."),
            "shape": list(t.shape),
        }
    if isinstance(value, np.ndarray):
        return _encode(torch.from_numpy(np.ascontiguousarray(value)))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_encode(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(
        "Expected JSON-compatible state (numbers, strings, lists, dicts, tensors), got "
        f"{type(value).__name__}."
    )


def _decode(value: Any) -> Any:
    if isinstance(value, dict):
        if "__tensor__" in value:
            dtype = getattr(torch, value["dtype"])
            return torch.tensor(value["__tensor__"], dtype=dtype).reshape(value["shape"])
        return {k: _decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value


def _optional_float(value: Any, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, torch.Tensor):
        value = value.item()
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"Expected `{name}` to be a number or None, got {type(value).__name__}."
        ) from err
    if not math.isfinite(out):
        raise ValueError(f"Expected `{name}` to be finite, got {out}.")
    return out


class SelectionStore:
    """Crash-safe, single-owner storage of a selection run.

    Opening the store takes the lock; close it (or use it as a context
    manager) to release it. Every mutating method has written the new state
    to disk when it returns.

    Args:
        path: the JSON state file; created (with its directory) if missing.

    Keyword Args:
        config: configuration to record in a new state file; for an existing
            file it is merged over the stored configuration.

    Raises:
        StateLockedError: another process holds the state.
        StateCorruptError: the file is not a selection state.

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     with SelectionStore(f"{d}/state.json", config={"gamma": 0.99}) as store:
        ...         _ = store.add_candidates([{"id": "a", "ope": 1.0}, {"id": "b"}])
        ...         obs = store.record("b", 12.5, seed=3, observation_id="ep-1")
        ...         again = store.record("b", 12.5, seed=3, observation_id="ep-1")  # retry
        ...     with SelectionStore(f"{d}/state.json") as store:
        ...         [(o.candidate, o.value, o.seed) for o in store.observations]
        [('b', 12.5, 3)]
    """

    def __init__(self, path: str | os.PathLike, *, config: Mapping[str, Any] | None = None) -> None:
        self.path = Path(path).expanduser().absolute()
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self._mutex = threading.RLock()
        self._lock_fd: int | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._acquire_lock()
        try:
            self._remove_stale_temporaries()
            if self.path.exists():
                self._state = self._read()
            else:
                now = _now()
                self._state = {
                    "format": FORMAT,
                    "version": FORMAT_VERSION,
                    "created_at": now,
                    "updated_at": now,
                    "revision": 0,
                    "config": {},
                    "candidates": [],
                    "distances": None,
                    "next_seed": 0,
                    "observations": [],
                }
            self._rebuild_indices()
            if config is not None or not self.path.exists():
                self._state["config"].update(_encode(dict(config or {})))
                self._write()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------- lifecycle

    def _acquire_lock(self) -> None:
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                text = os.pread(fd, 4096, 0).decode(errors="replace")
            finally:
                os.close(fd)
            pid, holder = None, ""
            try:
                info = json.loads(text)
                pid, holder = int(info["pid"]), str(info.get("host", ""))
            except (ValueError, KeyError, TypeError):
                pass
            raise StateLockedError(self.path, pid, holder) from None
        os.ftruncate(fd, 0)
        os.pwrite(
            fd,
            json.dumps(
                {"pid": os.getpid(), "host": socket.gethostname(), "since": _now()}
            ).encode(),
            0,
        )
        os.fsync(fd)
        self._lock_fd = fd

    def close(self) -> None:
        """Release the lock; the store cannot be used afterwards."""
        with self._mutex:
            if self._lock_fd is None:
                return
            try:
                os.ftruncate(self._lock_fd, 0)
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            finally:
                os.close(self._lock_fd)
                self._lock_fd = None

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._lock_fd is None

    def __enter__(self) -> SelectionStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def _check_open(self) -> None:
        if self._lock_fd is None:
            raise ValueError(f"The store for {self.path} is closed; open a new SelectionStore.")

    # -------------------------------------------------------------------- I/O

    def _remove_stale_temporaries(self) -> None:
        # Left by a writer killed between creating and renaming its temporary file.
        for stale in self.path.parent.glob(f".{self.path.name}.*.tmp"):
            stale.unlink(missing_ok=True)

    def _read(self) -> dict[str, Any]:
        try:
            with self.path.open(encoding="utf-8") as f:
                state = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise StateCorruptError(
                f"Selection state {self.path} is not valid JSON ({err}); it was edited or "
                "written by "
                "another tool. Restore it from a copy or start a new state file."
            ) from err
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            raise StateCorruptError(
                f"Expected {self.path} to be a selection state with format {FORMAT!r}, "
                f"got {state.get('format') if isinstance(state, dict) else type(state).__name__!r}."
            )
        if state.get("version") != FORMAT_VERSION:
            raise StateCorruptError(
                f"Expected selection state version {FORMAT_VERSION} in {self.path}, got "
                f"{state.get('version')!r}; "
                "upgrade torchrl_aops."
            )
        # Dedupe defensively (the writer never stores an id twice): keep the first.
        seen: set[str] = set()
        observations = []
        for record in state.get("observations", []):
            if record["id"] not in seen:
                seen.add(record["id"])
                observations.append(record)
        state["observations"] = observations
        return state

    def _write(self) -> None:
        self._state["revision"] = int(self._state.get("revision", 0)) + 1
        self._state["updated_at"] = _now()
        payload = json.dumps(self._state, indent=1, sort_keys=False) + "\n"
        atomic_write_text(self.path, payload)

    def _rebuild_indices(self) -> None:
        self._cand_index = {c["id"]: i for i, c in enumerate(self._state["candidates"])}
        self._obs_index = {o["id"]: i for i, o in enumerate(self._state["observations"])}

    # ------------------------------------------------------------ candidates

    @property
    def candidates(self) -> tuple[dict[str, Any], ...]:
        """Candidate records in index order (copies)."""
        return tuple(dict(c) for c in self._state["candidates"])

    @property
    def candidate_ids(self) -> list[str]:
        """Candidate ids in index order."""
        return [c["id"] for c in self._state["candidates"]]

    def index(self, candidate: int | str) -> int:
        """Index of a candidate given its id or index."""
        n = len(self._state["candidates"])
        if isinstance(candidate, str):
            if candidate not in self._cand_index:
                raise KeyError(
                    f"Unknown candidate {candidate!r}; the store has {n} candidates. "
                    "Add it with `add_candidates` first."
                )
            return self._cand_index[candidate]
        if isinstance(candidate, bool) or not isinstance(candidate, (int, np.integer)):
            raise TypeError(
                f"Expected `candidate` to be an id or an index, got {type(candidate).__name__}."
            )
        if not 0 <= candidate < n:
            raise IndexError(f"Expected `candidate` index in [0, {n}), got {candidate}.")
        return int(candidate)

    def add_candidates(self, records: Iterable[Mapping[str, Any] | Any]) -> list[str]:
        """Add candidates, or update the fields of known ones; never removes any.

        Args:
            records: mappings with at least `"id"` (and optionally `"path"`,
                `"ope"`, `"ope_stderr"`, `"status"`, ...), or objects with a
                `to_dict()` method such as `checkpoints.Candidate`.

        Returns:
            The ids that were new, in the order they were added.
        """
        with self._mutex:
            self._check_open()
            added = []
            for record in records:
                rec = dict(record.to_dict() if hasattr(record, "to_dict") else record)
                cid = rec.get("id")
                if not isinstance(cid, str) or not cid:
                    raise ValueError(
                        "Expected every candidate record to have a non-empty string 'id', got "
                        f"{cid!r}."
                    )
                for key in ("ope", "ope_stderr"):
                    if key in rec:
                        rec[key] = _optional_float(rec[key], f"{key} of candidate {cid!r}")
                rec = _encode(rec)
                if cid in self._cand_index:
                    self._state["candidates"][self._cand_index[cid]].update(rec)
                else:
                    rec.setdefault("ope", None)
                    rec.setdefault("ope_stderr", None)
                    self._cand_index[cid] = len(self._state["candidates"])
                    self._state["candidates"].append(rec)
                    added.append(cid)
            self._write()
            return added

    def set_ope(
        self, candidate: int | str, value: float | None, stderr: float | None = None
    ) -> None:
        """Record the off-policy estimate of a candidate and its standard error."""
        with self._mutex:
            self._check_open()
            rec = self._state["candidates"][self.index(candidate)]
            rec["ope"] = _optional_float(value, "value")
            rec["ope_stderr"] = _optional_float(stderr, "stderr")
            self._write()

    @property
    def distances(self) -> torch.Tensor | None:
        """The stored `(K, K)` float64 distance matrix, or `None`."""
        d = self._state["distances"]
        return None if d is None else torch.tensor(d, dtype=torch.float64)

    def set_distances(
        self, distances: torch.Tensor | np.ndarray | Sequence[Sequence[float]]
    ) -> None:
        """Store the `(K, K)` distances between the candidates, in index order."""
        with self._mutex:
            self._check_open()
            d = torch.as_tensor(np.asarray(distances, dtype=np.float64))
            k = len(self._state["candidates"])
            if d.shape != (k, k):
                raise ValueError(
                    f"Expected `distances` of shape ({k}, {k}) for {k} candidates, got "
                    f"{tuple(d.shape)}."
                )
            self._state["distances"] = d.tolist()
            self._write()

    # ---------------------------------------------------------------- config

    @property
    def config(self) -> dict[str, Any]:
        """Recorded configuration (a decoded copy)."""
        return _decode(json.loads(json.dumps(self._state["config"])))

    def update_config(self, **values: Any) -> None:
        """Merge `values` into the recorded configuration."""
        with self._mutex:
            self._check_open()
            self._state["config"].update(_encode(values))
            self._write()

    def reserve_seeds(self, n: int = 1) -> list[int]:
        """Hand out `n` episode seeds never handed out before by this state.

        The counter is saved before returning, so a resumed run does not reuse
        the seeds of episodes that were started but never recorded.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"Expected `n` to be a positive integer, got {n!r}.")
        with self._mutex:
            self._check_open()
            start = int(self._state.get("next_seed", 0))
            self._state["next_seed"] = start + n
            self._write()
            return list(range(start, start + n))

    def reserve(
        self, candidate: int | str, *, info: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """Reserve the next seed for an episode of `candidate` run outside this process.

        The reservation (candidate, seed, time, `info`) is on disk when this
        returns, in the same write as the seed counter, so two callers never
        get the same seed. It stays pending until an observation with its
        seed is recorded (see :attr:`pending_reservations`).

        Returns:
            The reservation record `{"candidate", "index", "seed", "timestamp", "info"}`.
        """
        with self._mutex:
            self._check_open()
            idx = self.index(candidate)
            seed = int(self._state.get("next_seed", 0))
            record = {
                "candidate": self._state["candidates"][idx]["id"],
                "index": idx,
                "seed": seed,
                "timestamp": _now(),
                "info": _encode(dict(info or {})),
            }
            self._state["next_seed"] = seed + 1
            self._state.setdefault("reservations", []).append(record)
            try:
                self._write()
            except BaseException:
                self._state["reservations"].pop()
                self._state["next_seed"] = seed
                raise
            return dict(record)

    @property
    def reservations(self) -> tuple[dict[str, Any], ...]:
        """Every reservation made by :meth:`reserve`, in order (copies)."""
        return tuple(dict(r) for r in self._state.get("reservations", []))

    def pending_reservations(self, seed_of: Any = None) -> tuple[dict[str, Any], ...]:
        """Reservations without an observation of their seed yet.

        Args:
            seed_of: maps a reservation's seed to the seed its observation is
                recorded with (identity if `None`).
        """
        observed = {o["seed"] for o in self._state["observations"]}
        fn = seed_of or (lambda s: s)
        return tuple(r for r in self.reservations if fn(r["seed"]) not in observed)

    # ---------------------------------------------------------- observations

    @property
    def observations(self) -> tuple[Observation, ...]:
        """The observation log, in the order it was recorded."""
        return tuple(Observation(**o) for o in self._state["observations"])

    def __len__(self) -> int:
        return len(self._state["observations"])

    def __contains__(self, observation_id: object) -> bool:
        return observation_id in self._obs_index

    def record(
        self,
        candidate: int | str,
        value: float,
        *,
        seed: int | None = None,
        observation_id: str | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> Observation:
        """Append one episodic return to the log and write the state to disk.

        Args:
            candidate: id or index of the candidate that ran the episode.
            value: the (discounted) episodic return.
            seed: the episode seed.
            observation_id: unique id of this episode; a retry with an id
                already in the log returns the stored observation unchanged.
            info: extra JSON-compatible details.

        Returns:
            The stored :class:`Observation`; it is on disk when this returns.

        Raises:
            ValueError: `value` is not finite, or `observation_id` is already
                in the log for another candidate, value or seed.
        """
        with self._mutex:
            self._check_open()
            idx = self.index(candidate)
            cid = self._state["candidates"][idx]["id"]
            val = float(value.item() if isinstance(value, torch.Tensor) else value)
            if not math.isfinite(val):
                raise ValueError(
                    f"Expected `value` to be finite, got {val} for candidate {cid!r}; "
                    "drop the episode or fix the environment's reward."
                )
            if seed is not None and (
                isinstance(seed, bool) or not isinstance(seed, (int, np.integer))
            ):
                raise TypeError(f"Expected `seed` to be an int or None, got {type(seed).__name__}.")
            seed = None if seed is None else int(seed)
            oid = uuid.uuid4().hex if observation_id is None else str(observation_id)
            if oid in self._obs_index:
                existing = Observation(**self._state["observations"][self._obs_index[oid]])
                if (existing.candidate, existing.value, existing.seed) != (cid, val, seed):
                    raise ValueError(
                        f"Observation id {oid!r} is already recorded for candidate "
                        f"{existing.candidate!r} "
                        f"with value {existing.value} and seed {existing.seed}, got candidate "
                        f"{cid!r}, value "
                        f"{val}, seed {seed}; observation ids must be unique per episode."
                    )
                return existing
            obs = Observation(oid, cid, idx, val, seed, _now(), _encode(dict(info or {})))
            self._state["observations"].append(obs.to_dict())
            self._obs_index[oid] = len(self._state["observations"]) - 1
            try:
                self._write()
            except BaseException:
                self._state["observations"].pop()
                del self._obs_index[oid]
                raise
            return obs

    def replay(self, selector: Any, *, start: int = 0) -> int:
        """Feed the logged returns to `selector.observe(index, value)`, in order.

        Args:
            selector: anything with `observe(index, value)`, such as an
                `ActivePolicySelector` over the candidates in index order.
            start: number of leading observations to skip (already observed).

        Returns:
            The number of observations replayed.
        """
        records = self._state["observations"][start:]
        for record in records:
            selector.observe(record["index"], record["value"])
        return len(records)

    # ------------------------------------------------------- selector state
