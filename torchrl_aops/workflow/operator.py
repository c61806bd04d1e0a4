"""An operator in the loop (ask / tell): episodes run on a robot, or anywhere else.

`select --budget 0` prepares an output directory (candidates, FQE,
fingerprints, the state) and runs no episode. Then, from any process, as
often as the lab's own scheduler wants:

- :func:`suggest` reserves the next candidate(s) to run, each with an
  episode seed: two operators never get the same slot;
- :func:`observe` records a return measured elsewhere (idempotent by
  observation id; refuses unknown candidates, non-finite returns and seeds
  that were not reserved unless `unplanned=True`), leaving nothing changed
  when it refuses;
- :func:`status` reports the recommendation, P(best), the expected regret,
  the rollouts per candidate and the pending reservations.

The state is the :class:`~torchrl_aops.workflow.store.SelectionStore` that
`select` uses, so `select --resume` continues a run that operators started,
and operators continue one that `select` started. Every call takes the
store's lock (waiting up to `timeout` seconds for another holder).

Examples:
    >>> import tempfile, torch
    >>> from torchrl_aops.workflow.store import SelectionStore
    >>> d = tempfile.mkdtemp()
    >>> with SelectionStore(f"{d}/state.db", config={"seed": 0}) as s:
    ...     _ = s.add_candidates([{"id": "a", "ope": 1.0}, {"id": "b", "ope": 2.0}])
    ...     s.set_distances(torch.tensor([[0.0, 1.0], [1.0, 0.0]]))
    >>> (slot,) = suggest(d)
    >>> _ = observe(d, slot.candidate, -3.5, seed=slot.seed)
    >>> status(d).num_rollouts, status(d).pending
    (1, ())
"""

from __future__ import annotations

import math
import os
import uuid
from dataclasses import asdict, dataclass
from typing import Any

from .loop import episode_seed
from .rundir import RunDir
from .store import Observation, SelectionStore

__all__ = [
    "OperatorStatus",
    "Suggestion",
    "observe",
    "status",
    "suggest",
]


@dataclass(frozen=True)
class Suggestion:
    """One reserved slot: run `checkpoint` with `seed`, then `observe` its return.

    Attributes:
        candidate: the candidate id (what :func:`observe` takes).
        checkpoint: absolute path of its checkpoint, or `None` if unknown.
        seed: the episode seed to run it with.
        index: its index in the store.
        observation_id: the id :func:`observe` records it under by default.
    """

    candidate: str
    checkpoint: str | None
    seed: int
    index: int
    observation_id: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible record (one line of `suggest --json`)."""
        return asdict(self)


@dataclass(frozen=True)
class OperatorStatus:
    """Where a selection run stands.

    Attributes:
        recommended: id of the recommended candidate.
        checkpoint: its checkpoint path, or `None`.
        probability_best: its posterior probability of being the best.
        expected_regret: posterior expected simple regret of recommending it.
        posterior_mean: its posterior mean.
        posterior_std: its posterior std.
        num_rollouts: returns recorded.
        budget: the budget recorded by `select` (`None` if none).
        rollouts: returns per candidate id.
        pending: pending reservations `{"candidate", "seed", "timestamp"}`.
    """

    recommended: str
    checkpoint: str | None
    probability_best: float
    expected_regret: float
    posterior_mean: float
    posterior_std: float
    num_rollouts: int
    budget: int | None
    rollouts: dict[str, int]
    pending: tuple[dict[str, Any], ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible record (`status --json`)."""
        out = asdict(self)
        out["pending"] = [dict(p) for p in self.pending]
        return out


_NOT_PREPARED = "prepare it with `torchrl-aops select ... --budget 0 --out OUT` first"
_NO_DISTANCES = "run `torchrl-aops select ... --budget 0` to finish preparing it"


def _open(out: str | os.PathLike, timeout: float) -> tuple[RunDir, SelectionStore]:
    """The run directory and its store (taking the lock, waiting up to `timeout` seconds)."""
    run_dir = RunDir(out)
    run_dir.require_state(_NOT_PREPARED)
    return run_dir, run_dir.open_store(timeout=timeout)


def _seed_of(store: SelectionStore):
    run_seed = int(store.config.get("seed", 0))
    return lambda slot: episode_seed(run_seed, slot)


def suggest(out: str | os.PathLike, n: int = 1, *, timeout: float = 60.0) -> list[Suggestion]:
    """Reserve the next `n` candidates to run, each with its own episode seed.

    The selector conditions on every pending reservation (as on a running
    episode), so concurrent operators spread over candidates as parallel
    workers of `select` do.

    Args:
        out: output directory of a `select` run (prepared with `--budget 0` or not).
        n: number of slots to reserve.

    Keyword Args:
        timeout: seconds to wait for the store's lock.

    Returns:
        The reserved :class:`Suggestion` s, in order.

    Raises:
        ValueError: no prepared state in `out`, or `n < 1`.
        StateLockedError: the lock stayed held for `timeout` seconds.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"Expected `n` to be a positive int, got {n!r}.")
    run_dir, store = _open(out, timeout)
    with store:
        selector = run_dir.selector(store, hint=_NO_DISTANCES)
        seed_of = _seed_of(store)
        pending = [r["index"] for r in store.pending_reservations(seed_of)]
        picks = selector.suggest(n, pending=pending)
        records = store.candidates
        result = []
        for k in picks:
            rec = store.reserve(int(k), info={"source": "operator"})
            s = seed_of(rec["seed"])
            result.append(
                Suggestion(
                    rec["candidate"],
                    run_dir.checkpoint_path(store, records[k]),
                    s,
                    int(k),
                    f"episode-{s}",
                )
            )
        run_dir.save_snapshot(store, selector)
    return result


def _value(value: Any) -> float:
    try:
        val = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"Expected `return` to be a number, got {value!r}.") from None
    if not math.isfinite(val):
        raise ValueError(
            f"Expected `return` to be finite, got {val}; drop the episode or fix its reward."
        )
    return val


def observe(
    out: str | os.PathLike,
    candidate: str,
    value: float,
    *,
    seed: int | None = None,
    observation_id: str | None = None,
    unplanned: bool = False,
    info: dict[str, Any] | None = None,
    timeout: float = 60.0,
) -> Observation:
    """Record the return of an episode run elsewhere; nothing changes when it is refused.

    Args:
        out: output directory of the run.
        candidate: candidate id (as :func:`suggest` gives it), or its checkpoint
            path (relative to the checkpoint directory, or absolute).
        value: the episode's (discounted) return; negative values are fine.

    Keyword Args:
        seed: the seed of the reserved slot (from :func:`suggest`).
        observation_id: unique id of the episode (default `"episode-<seed>"`);
            recording the same id again returns the stored observation.
        unplanned: accept a return without a reserved seed (an episode run
            on the operator's own initiative); its seed is then optional.
        info: extra JSON-compatible details to store.
        timeout: seconds to wait for the store's lock.

    Returns:
        The stored :class:`~torchrl_aops.workflow.store.Observation`.

    Raises:
        ValueError: unknown candidate, non-finite return, a seed that was
            not reserved (or reserved for another candidate, or already
            observed under another id) without `unplanned`, or an id already
            used for another episode.
    """
    val = _value(value)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise ValueError(f"Expected `seed` to be a non-negative int, got {seed!r}.")
    run_dir, store = _open(out, timeout)
    with store:
        ids = store.candidate_ids
        candidate = run_dir.candidate_id(store, candidate)
        if candidate not in ids:
            shown = ", ".join(repr(c) for c in ids[:5]) + (", ..." if len(ids) > 5 else "")
            raise ValueError(
                f"Unknown candidate {candidate!r}; this run has {len(ids)} candidates "
                f"({shown}). Use an id printed by `suggest` or `status`."
            )
        oid = observation_id
        if oid is None:
            oid = f"episode-{seed}" if seed is not None else f"unplanned-{uuid.uuid4().hex}"
        if oid in store:
            return store.record(candidate, val, seed=seed, observation_id=oid)  # same or raises
        if not unplanned:
            if seed is None:
                raise ValueError(
                    f"Expected `--seed` of a slot reserved by `suggest` for {candidate!r}; pass "
                    "it, or --unplanned for an episode that was not suggested."
                )
            seed_of = _seed_of(store)
            slots = [r for r in store.reservations if seed_of(r["seed"]) == seed]
            if not slots:
                raise ValueError(
                    f"Seed {seed} was not reserved in this run; use the seed printed by "
                    "`suggest`, or pass --unplanned."
                )
            if slots[0]["candidate"] != candidate:
                raise ValueError(
                    f"Seed {seed} was reserved for candidate {slots[0]['candidate']!r}, not "
                    f"{candidate!r}; check the candidate, or pass --unplanned."
                )
            if any(o.seed == seed for o in store.observations):
                raise ValueError(
                    f"Seed {seed} already has a recorded return (under another observation "
                    "id); pass the same --id to retry, or --unplanned for a new episode."
                )
        details = {"source": "operator", "unplanned": bool(unplanned), **dict(info or {})}
        # The row and nothing else: whoever reads next (`suggest`, `status`, `select
        # --resume`, `report`) brings the snapshot up to date with the log.
        return store.record(candidate, val, seed=seed, observation_id=oid, info=details)


def status(out: str | os.PathLike, *, timeout: float = 60.0) -> OperatorStatus:
    """Where the run in `out` stands (see :class:`OperatorStatus`)."""
    run_dir, store = _open(out, timeout)
    with store:
        selector = run_dir.selector(store, hint=_NO_DISTANCES)
        records = store.candidates
        k = selector.recommend()
        mean, std = selector.posterior()
        counts: dict[str, int] = {r["id"]: 0 for r in records}
        for o in store.observations:
            counts[o.candidate] += 1
        seed_of = _seed_of(store)
        pending = tuple(
            {"candidate": r["candidate"], "seed": seed_of(r["seed"]), "timestamp": r["timestamp"]}
            for r in store.pending_reservations(seed_of)
        )
        budget = store.config.get("budget")
        return OperatorStatus(
            recommended=records[k]["id"],
            checkpoint=run_dir.checkpoint_path(store, records[k]),
            probability_best=float(selector.probability_best()[k]),
            expected_regret=float(selector.expected_regret()),
            posterior_mean=float(mean[k]),
            posterior_std=float(std[k]),
            num_rollouts=len(store),
            budget=None if budget is None else int(budget),
            rollouts=counts,
            pending=pending,
        )
