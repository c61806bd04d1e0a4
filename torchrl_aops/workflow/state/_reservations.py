"""The slots of a state: numbered episodes handed out before they run, and their release.

Slots are numbered 0, 1, 2, ... in the order they are reserved, by `select` and by
operators alike; the counter is saved with each reservation, so a resumed run never
hands out a number twice. A reservation stays pending until a return with its seed is
recorded or it is released.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

from ...errors import ArgumentError, NotFoundError
from ._codec import dumps, encode, utc_now
from ._db import reservation_rows
from ._parts import StoreParts


class Reservations(StoreParts):
    """The reservation methods of :class:`~torchrl_aops.workflow.state.store.SelectionStore`.

    A part of the store, not a store: it uses the store's connection, lock and log.
    """

    def reserve_seeds(self, n: int = 1) -> list[int]:
        """Hand out `n` episode seeds never handed out before by this state.

        The counter is saved before returning, so a resumed run does not reuse
        the seeds of episodes that were started but never recorded.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ArgumentError(f"Expected `n` to be a positive integer, got {n!r}.")
        with self._mutex:
            self._check_open()
            start = self._next_seed
            self._commit([self._set_meta("next_seed", start + n)])
            self._next_seed = start + n
            return list(range(start, start + n))

    @property
    def num_reserved(self) -> int:
        """Slots handed out so far (by :meth:`reserve` and :meth:`reserve_seeds`)."""
        return self._next_seed

    def reserve_many(
        self, candidates: Sequence[int | str], *, info: Mapping[str, Any] | None = None
    ) -> list[dict[str, Any]]:
        """Reserve one slot per entry of `candidates`, all in one transaction (see :meth:`reserve`).

        The batch is on disk whole when this returns, or not at all: a
        process killed during the call leaves no part of it reserved.

        Returns:
            The reservation records, in the order of `candidates`.
        """
        with self._mutex:
            self._check_open()
            indices = [self.index(c) for c in candidates]  # all checked before any is written
            start, now = self._next_seed, utc_now()
            extra = encode(dict(info or {}))
            records = [
                {
                    "candidate": self._candidates[idx]["id"],
                    "index": idx,
                    "seed": start + i,
                    "timestamp": now,
                    "info": extra,
                }
                for i, idx in enumerate(indices)
            ]
            if not records:
                return []
            self._commit(
                [
                    self._set_meta("next_seed", start + len(records)),
                    *(
                        (
                            "INSERT INTO reservations (seed, record) VALUES (?, ?)",
                            (r["seed"], dumps(r)),
                        )
                        for r in records
                    ),
                ]
            )
            self._next_seed = start + len(records)
            return [dict(r) for r in records]

    def release(self, slots: Sequence[int], seed_of: Any = None) -> list[dict[str, Any]]:
        """Free reserved slots that will never be run: they stop being pending.

        A released slot no longer counts against a budget, and every later
        suggestion stops conditioning on it; its number is never handed out
        again. The reservation row keeps its record, with a `"released"`
        time added. One transaction for all `slots`; a slot released before
        is left as it is (a retry).

        Args:
            slots: slot numbers (the reservations' `"seed"`).
            seed_of: maps a slot to the seed its observation is recorded with
                (identity if `None`), as in :meth:`pending_reservations`.

        Returns:
            The updated reservation records, in the order of `slots`; one released
            before has `"already_released": True` (and its first release time).

        Raises:
            KeyError: a slot was never reserved.
            ValueError: a slot already has a recorded return (retract the
                return instead).
        """
        with self._mutex:
            self._check_open()
            found = {r["seed"]: r for r in self.reservations}
            observed = {o.seed for o in self._observations}
            fn = seed_of or (lambda s: s)
            now, out, changed = utc_now(), [], []
            for slot in slots:
                if int(slot) not in found:
                    raise NotFoundError(
                        f"Slot {slot} was never reserved in {self.path} ({self._next_seed} "
                        "handed out); use a slot listed by `status`."
                    )
                record = dict(found[int(slot)])
                if "released" in record:
                    out.append({**record, "already_released": True})  # a retry: unchanged
                    continue
                seed = fn(record["seed"])
                if seed in observed:
                    gone = [o.id for o in self._observations if o.seed == seed]
                    if all(i in self._retracted for i in gone):
                        raise ArgumentError(
                            f"Slot {slot}'s return ({', '.join(gone)}) was retracted; the slot "
                            "stays used and cannot be released: ask for a new one (`suggest`)."
                        )
                    raise ArgumentError(
                        f"Slot {slot} already has a recorded return; retract the return "
                        "(`torchrl-aops retract`) instead of releasing its slot."
                    )
                record["released"] = now
                changed.append(record)
                out.append(record)
            if changed:
                self._commit(
                    [
                        (
                            "UPDATE reservations SET record = ? WHERE seed = ?",
                            (dumps(r), r["seed"]),
                        )
                        for r in changed
                    ]
                )
            return out

    def reserve(
        self, candidate: int | str, *, info: Mapping[str, Any] | None = None
    ) -> dict[str, Any]:
        """Reserve the next slot (numbered by the record's `"seed"`) for an episode of `candidate`.

        Slots are numbered 0, 1, 2, ... in the order they are reserved, by
        `select` and by operators alike; the episode of slot `n` of a run
        seeded `s` is played with seed `torchrl_aops.workflow.loop.episode_seed(s, n)`.
        The reservation (candidate, slot, time, `info`) is on disk when this
        returns, in the same write as the counter, so two callers never get
        the same slot. It stays pending until an observation with its seed is
        recorded (see :meth:`pending_reservations`).

        Returns:
            The reservation record `{"candidate", "index", "seed", "timestamp", "info"}`.
        """
        with self._mutex:
            self._check_open()
            idx = self.index(candidate)
            seed = self._next_seed
            record = {
                "candidate": self._candidates[idx]["id"],
                "index": idx,
                "seed": seed,
                "timestamp": utc_now(),
                "info": encode(dict(info or {})),
            }
            self._commit(
                [
                    self._set_meta("next_seed", seed + 1),
                    (
                        "INSERT INTO reservations (seed, record) VALUES (?, ?)",
                        (seed, dumps(record)),
                    ),
                ]
            )
            self._next_seed = seed + 1
            return dict(record)

    @property
    def reservations(self) -> tuple[dict[str, Any], ...]:
        """Every reservation made by :meth:`reserve`, in order (copies)."""
        with self._mutex:
            if self._frozen_reservations is not None:  # a store read by `read_only`
                return tuple(dict(r) for r in self._frozen_reservations)
            rows = reservation_rows(self._check_open())
        return tuple(json.loads(r) for (r,) in rows)

    def pending_reservations(self, seed_of: Any = None) -> tuple[dict[str, Any], ...]:
        """Reservations neither released nor with an observation of their seed yet.

        A slot whose return was retracted is not pending again: its episode ran.

        Args:
            seed_of: maps a reservation's seed to the seed its observation is
                recorded with (identity if `None`).
        """
        observed = {o.seed for o in self._observations}
        fn = seed_of or (lambda s: s)
        return tuple(
            r for r in self.reservations if "released" not in r and fn(r["seed"]) not in observed
        )
