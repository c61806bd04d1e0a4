"""The observation log of a state: returns, their retractions, and the trace beside them.

The log is append-only: a return is one row, never changed or deleted; a retraction is
a row of its own, and the trace (what `select` reported after a return) one more. An
observation id recorded twice (a worker retrying after a crash) is stored once.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from typing import Any

import numpy as np

from ...errors import ArgumentError, ArgumentTypeError, NotFoundError
from ...selection.returns import check_return
from ._codec import dumps, encode, utc_now
from ._db import OBS_COLUMNS, observation_of
from ._parts import StoreParts
from ._records import Observation


class ObservationLog(StoreParts):
    """The log's methods of :class:`~torchrl_aops.workflow.state.store.SelectionStore`.

    A part of the store, not a store: it uses the store's connection, lock and candidates.
    """

    # ---------------------------------------------------------- observations

    @property
    def observations(self) -> tuple[Observation, ...]:
        """The returns the selector sees: the log in recorded order, less retracted entries."""
        return tuple(self._live)

    @property
    def retractions(self) -> tuple[dict[str, Any], ...]:
        """`{"id", "timestamp", "info"}` of each retracted observation, in retraction order."""
        return tuple(dict(r) for r in self._retracted.values())

    @property
    def num_logged(self) -> int:
        """Every observation ever recorded, the retracted ones included (never decreases)."""
        return len(self._observations)

    def __len__(self) -> int:
        return len(self._live)

    def __contains__(self, observation_id: object) -> bool:
        """Whether the id was ever recorded (a retracted id stays taken)."""
        return observation_id in self._obs_index

    def observation(self, observation_id: str) -> Observation:
        """The logged observation with this id (retracted or not).

        Raises:
            KeyError: no observation has this id.
        """
        if observation_id not in self._obs_index:
            shown = ", ".join(repr(o.id) for o in self._live[-3:])
            raise NotFoundError(
                f"No observation {observation_id!r} in {self.path} ({len(self._live)} returns"
                + (f"; the last: {shown}" if shown else "")
                + "); use an id printed by `observe` or listed by `report`."
            )
        return self._observations[self._obs_index[observation_id]]

    def retract(self, observation_id: str, *, info: Mapping[str, Any] | None = None) -> Observation:
        """Withdraw a logged return: it stays in the log, marked, and no selector sees it.

        The retraction is a row of its own (with its time and `info`), written
        in one transaction; the observation row is never changed or deleted,
        so the log stays append-only and a replay (a resumed run, `status`,
        `report`) gives the selector that never saw the return. Its id stays
        taken, and the slot of its seed stays used: run the episode again as a
        new one. Retracting an id again returns it unchanged (a retry).

        Returns:
            The retracted :class:`Observation`.

        Raises:
            KeyError: no observation has this id.
        """
        with self._mutex:
            self._check_open()
            obs = self.observation(str(observation_id))
            if obs.id in self._retracted:
                return obs
            record = {"id": obs.id, "timestamp": utc_now(), "info": encode(dict(info or {}))}
            self._commit(
                [
                    (
                        "INSERT INTO retractions (id, timestamp, info) VALUES (?, ?, ?)",
                        (obs.id, record["timestamp"], dumps(record["info"])),
                    )
                ]
            )
            self._retracted[obs.id] = record
            self._live = [o for o in self._live if o.id != obs.id]
            return obs

    def record(
        self,
        candidate: int | str,
        value: float,
        *,
        seed: int | None = None,
        observation_id: str | None = None,
        info: Mapping[str, Any] | None = None,
    ) -> Observation:
        """Append one episodic return to the log, durably.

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
            ValueError: `value` is not finite or beyond `1e100` in magnitude (what
                a selector would refuse when the log is replayed), or
                `observation_id` is already in the log for another candidate,
                value or seed.
        """
        with self._mutex:
            conn = self._check_open()
            idx = self.index(candidate)
            cid = self._candidates[idx]["id"]
            val = check_return(value, of=f"candidate {cid!r}")  # what a selector accepts
            if seed is not None and (
                isinstance(seed, bool) or not isinstance(seed, (int, np.integer))
            ):
                raise ArgumentTypeError(
                    f"Expected `seed` to be an int or None, got {type(seed).__name__}."
                )
            seed = None if seed is None else int(seed)
            if seed is not None and not -(2**63) <= seed < 2**63:  # an SQLite INTEGER
                raise ArgumentError(f"Expected `seed` to fit in 64 bits, got {seed}.")
            oid = uuid.uuid4().hex if observation_id is None else str(observation_id)
            if oid in self._retracted:
                raise ArgumentError(
                    f"Observation id {oid!r} was retracted at {self._retracted[oid]['timestamp']}; "
                    "its id stays taken: record the episode again under a new id."
                )
            if oid in self._obs_index:
                return self._same_as_logged(
                    self._observations[self._obs_index[oid]], cid, val, seed
                )
            obs = Observation(oid, cid, idx, val, seed, utc_now(), encode(dict(info or {})))
            cursor = self._commit(
                [
                    (
                        f"INSERT OR IGNORE INTO observations ({OBS_COLUMNS}) "
                        "VALUES (?, ?, ?, ?, ?, ?, ?)",
                        (oid, cid, idx, val, seed, obs.timestamp, dumps(obs.info)),
                    )
                ]
            )
            assert cursor is not None  # one statement was run
            if cursor.rowcount == 0:  # in the file but not in memory: cannot happen to an owner
                row = conn.execute(
                    f"SELECT {OBS_COLUMNS} FROM observations WHERE id = ?", (oid,)
                ).fetchone()
                return self._same_as_logged(observation_of(row), cid, val, seed)
            self._obs_index[oid] = len(self._observations)
            self._observations.append(obs)
            self._live.append(obs)
            return obs

    @staticmethod
    def _same_as_logged(
        existing: Observation, cid: str, val: float, seed: int | None
    ) -> Observation:
        if (existing.candidate, existing.value, existing.seed) != (cid, val, seed):
            raise ArgumentError(
                f"Observation id {existing.id!r} is already recorded for candidate "
                f"{existing.candidate!r} with value {existing.value} and seed {existing.seed}, "
                f"got candidate {cid!r}, value {val}, seed {seed}; observation ids must be "
                "unique per episode."
            )
        return existing

    # ----------------------------------------------------------------- trace

    @property
    def trace(self) -> tuple[dict[str, Any], ...]:
        """The trace entries (:meth:`add_trace`), in the order they were added (copies).

        The entry of a return retracted since has `"retracted": True`.
        """
        gone = self._retracted
        return tuple(
            {**t, "retracted": True} if str(t["observation_id"]) in gone else dict(t)
            for t in self._trace
        )

    def traced(self, observation_id: str) -> bool:
        """Whether the observation with this id has a trace entry."""
        return str(observation_id) in self._traced

    def add_trace(self, observation_id: str, record: Mapping[str, Any]) -> dict[str, Any]:
        """Append what was reported after the return `observation_id`, durably.

        A second entry for the same observation is not written: the first one is
        returned (a retry after a crash).

        Args:
            observation_id: the id of a logged return.
            record: JSON-compatible numbers and strings (`step`, `recommended`,
                `posterior_mean`, ...); stored with `observation_id` added.

        Returns:
            The stored entry.

        Raises:
            KeyError: no observation has this id.
        """
        with self._mutex:
            self._check_open()
            oid = self.observation(str(observation_id)).id  # raises for an unknown id
            if oid in self._traced:
                return dict(next(t for t in self._trace if t["observation_id"] == oid))
            entry = {**encode(dict(record)), "observation_id": oid}
            self._commit(
                [
                    (
                        "INSERT OR IGNORE INTO trace (observation_id, record) VALUES (?, ?)",
                        (oid, dumps(entry)),
                    )
                ]
            )
            self._trace.append(entry)
            self._traced.add(oid)
            return dict(entry)
