"""An operator in the loop (ask / tell): episodes run on a robot, or anywhere else.

`select --budget 0` prepares an output directory (candidates, FQE,
fingerprints, the state) and runs no episode. Then, from any process, as
often as the lab's own scheduler wants:

- :func:`suggest` reserves the next candidate(s) to run, each with an
  episode seed: two operators never get the same slot;
- :func:`observe` records a return measured elsewhere (idempotent by
  observation id; refuses unknown candidates, returns a selector would
  refuse (non-finite, or beyond `1e100` in magnitude) and seeds that were
  not reserved unless `unplanned=True`), leaving nothing changed when it
  refuses;
- :func:`status` reports the recommendation, P(best), the expected regret,
  the rollouts per candidate and the pending reservations.

The state is the :class:`~torchrl_aops.workflow.state.store.SelectionStore` that
`select` uses, so `select --resume` continues a run that operators started,
and operators continue one that `select` started. Every call takes the
store's lock (waiting up to `timeout` seconds for another holder).

Examples:
    >>> import tempfile, torch
    >>> from torchrl_aops.workflow.state.store import SelectionStore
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

import os
import uuid
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

from ..errors import ArgumentError
from ..selection.returns import check_return
from .loop import episode_seed
from .run._progress_file import read_progress
from .rundir import RunDir
from .state._records import ope_sources
from .state.store import Observation, SelectionStore

__all__ = [
    "MAX_SLOTS_PER_SUGGEST",
    "OperatorStatus",
    "Suggestion",
    "observe",
    "release",
    "retract",
    "status",
    "suggest",
]

# A run without a budget (prepared with `--budget 0`) caps one `suggest` call: reserving is
# about 1 ms a slot under the lock, and slots nobody runs only skew the next suggestions.
MAX_SLOTS_PER_SUGGEST = 1000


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
        pending: pending reservations `{"candidate", "seed", "timestamp",
            "age_s"}` (`age_s`: seconds since the slot was reserved).
        retracted: ids of the retracted observations.
        tolerance: the tolerance of `probability_good`, in return units (the one asked
            for, else the stop's default: a fifth of the spread of the posterior means).
        probability_good: the posterior probability that the recommendation is within
            `tolerance` of the best (what `select --stop-when-confident` reads).
        ope_progress: how far the off-policy estimates training beside a running `select`
            are (`"FQE 24/24 policies training: 35%, about 2 min left"`), or `None`.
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
    retracted: tuple[str, ...] = ()
    tolerance: float = 0.0
    probability_good: float = 0.0
    ope_progress: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible record (`status --json`)."""
        out = asdict(self)
        out["pending"] = [dict(p) for p in self.pending]
        out["retracted"] = list(self.retracted)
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

    The slots are reserved in one transaction: all of them, or (a call
    refused or killed) none.

    Returns:
        The reserved :class:`Suggestion` s, in order.

    Raises:
        ValueError: no prepared state in `out`, `n < 1`, `n` beyond the
            budget left (returns and pending slots count against it), or,
            in a run without a budget, beyond :data:`MAX_SLOTS_PER_SUGGEST`.
        StateLockedError: the lock stayed held for `timeout` seconds.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ArgumentError(f"Expected `n` to be a positive int, got {n!r}.")
    if n > MAX_SLOTS_PER_SUGGEST:  # refused before the lock is taken
        raise ArgumentError(_too_many(n))
    run_dir, store = _open(out, timeout)
    with store:
        selector = run_dir.selector(store, hint=_NO_DISTANCES)
        seed_of = _seed_of(store)
        pending = [r["index"] for r in store.pending_reservations(seed_of)]
        _check_budget(store, n, len(pending))
        picks = [int(k) for k in selector.suggest(n, pending=pending)]
        records = store.candidates
        result = []
        for rec in store.reserve_many(picks, info={"source": "operator"}):
            s, k = seed_of(rec["seed"]), int(rec["index"])
            result.append(
                Suggestion(
                    rec["candidate"],
                    run_dir.checkpoint_path(store, records[k]),
                    s,
                    k,
                    f"episode-{s}",
                )
            )
        run_dir.save_snapshot(store, selector)
    return result


def _too_many(n: int) -> str:
    return (
        f"Expected `n` (--n) at most {MAX_SLOTS_PER_SUGGEST} slots in one call, got {n}; reserve "
        "what operators will run soon (a slot nobody runs counts as pending until released)."
    )


def _check_budget(store: SelectionStore, n: int, num_pending: int) -> None:
    """Refuse `n` new slots beyond the run's budget (a budget of 0 or none: no budget)."""
    budget = int(store.config.get("budget") or 0)
    if budget <= 0:
        return
    left = budget - len(store) - num_pending
    if n > left:
        raise ArgumentError(
            f"Expected `n` (--n) at most the {max(left, 0)} slot(s) left of the run's budget of "
            f"{budget} ({len(store)} returns, {num_pending} pending), got {n}; raise the budget "
            "with `select --resume --budget N`, or free unreported slots with "
            "`torchrl-aops release OUT --all-unreported`."
        )


def _value(value: Any) -> float:
    """The return as a float, by the rule of every door (:func:`check_return`)."""
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ArgumentError(f"Expected `return` to be a number, got {value!r}.") from None
    return check_return(value, name="return")


def observe(
    out: str | os.PathLike,
    candidate: str,
    value: float | str,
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
        value: the episode's (discounted) return; negative values are fine (a string is
            read as a number, as the `observe` command passes it).

    Keyword Args:
        seed: the seed of the reserved slot (from :func:`suggest`).
        observation_id: unique id of the episode (default `"episode-<seed>"`);
            recording the same id again returns the stored observation.
        unplanned: accept a return without a reserved seed (an episode run
            on the operator's own initiative); its seed is then optional.
        info: extra JSON-compatible details to store.
        timeout: seconds to wait for the store's lock.

    Returns:
        The stored :class:`~torchrl_aops.workflow.state.store.Observation`.

    Raises:
        ValueError: unknown candidate, a non-finite return or one beyond
            `1e100` in magnitude, a seed that was
            not reserved (or reserved for another candidate, or already
            observed under another id) without `unplanned`, or an id already
            used for another episode.
    """
    val = _value(value)
    if seed is not None and (
        isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63
    ):
        raise ArgumentError(f"Expected `seed` to be a non-negative 64-bit int, got {seed!r}.")
    run_dir, store = _open(out, timeout)
    with store:
        ids = store.candidate_ids
        candidate = run_dir.candidate_id(store, candidate)
        if candidate not in ids:
            shown = ", ".join(repr(c) for c in ids[:5]) + (", ..." if len(ids) > 5 else "")
            raise ArgumentError(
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
                raise ArgumentError(
                    f"Expected `--seed` of a slot reserved by `suggest` for {candidate!r}; pass "
                    "it, or --unplanned for an episode that was not suggested."
                )
            seed_of = _seed_of(store)
            slots = [r for r in store.reservations if seed_of(r["seed"]) == seed]
            if not slots:
                raise ArgumentError(
                    f"Seed {seed} was not reserved in this run; use the seed printed by "
                    "`suggest`, or pass --unplanned."
                )
            if "released" in slots[0]:
                raise ArgumentError(
                    f"Seed {seed} was reserved, then released at {slots[0]['released']}; pass "
                    "--unplanned to record its episode anyway."
                )
            if slots[0]["candidate"] != candidate:
                raise ArgumentError(
                    f"Seed {seed} was reserved for candidate {slots[0]['candidate']!r}, not "
                    f"{candidate!r}; check the candidate, or pass --unplanned."
                )
            if any(o.seed == seed for o in store.observations):
                raise ArgumentError(
                    f"Seed {seed} already has a recorded return (under another observation "
                    "id); pass the same --id to retry, or --unplanned for a new episode."
                )
        details = {"source": "operator", "unplanned": bool(unplanned), **dict(info or {})}
        # The row and nothing else: whoever reads next (`suggest`, `status`, `select
        # --resume`, `report`) brings the snapshot up to date with the log.
        return store.record(candidate, val, seed=seed, observation_id=oid, info=details)


def status(
    out: str | os.PathLike, *, timeout: float = 60.0, tolerance: float | None = None
) -> OperatorStatus:
    """Where the run in `out` stands (see :class:`OperatorStatus`); `tolerance`: that of
    its `probability_good` (None: the stop's default rule).

    The state is read as it is, without its lock (a `select` may be writing it); `timeout`
    is for a state of torchrl_aops 0.1, which is migrated first under the lock."""
    from ..selection.posterior import check_tolerance

    tolerance = check_tolerance(tolerance)
    run_dir = RunDir(out)
    run_dir.require_state(_NOT_PREPARED)
    # Read without the lock, as `report` does: a `select` still running holds it.
    store = (
        SelectionStore.read_only(run_dir.state_file)
        if run_dir.state_file.is_file()
        else run_dir.open_store(timeout=timeout)  # a state of 0.1: migrated first
    )
    with store:
        selector = run_dir.selector(store, hint=_NO_DISTANCES)
        records = store.candidates
        k = selector.recommend()
        mean, std = selector.posterior()
        counts: dict[str, int] = {r["id"]: 0 for r in records}
        for o in store.observations:
            counts[o.candidate] += 1
        seed_of = _seed_of(store)
        now = datetime.now(UTC)
        pending = tuple(
            {
                "candidate": r["candidate"],
                "seed": seed_of(r["seed"]),
                "timestamp": r["timestamp"],
                "age_s": round((now - datetime.fromisoformat(r["timestamp"])).total_seconds(), 3),
            }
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
            retracted=tuple(r["id"] for r in store.retractions),
            tolerance=selector.tolerance() if tolerance is None else tolerance,
            probability_good=selector.probability_good(tolerance),
            ope_progress=None if ope_sources(records) else read_progress(run_dir.ope_progress_file),
        )


def retract(
    out: str | os.PathLike,
    observation_id: str,
    *,
    reason: str | None = None,
    timeout: float = 60.0,
) -> Observation:
    """Withdraw a recorded return (a wrong value, an episode that did not count).

    The retraction is written to the log as an entry of its own: the return
    stays there, marked, and the selector is rebuilt without it, so `status`,
    `report` and `select --resume` all read the run as if it had never been
    observed. Its observation id stays taken and its slot stays used: run the
    episode again as a new one (`observe ... --unplanned`, or the next
    `suggest`). Retracting the same id again is a no-op.

    This works on a state whose log holds a return the selector refuses (one
    recorded before every door checked returns): it needs no selector.

    Args:
        out: output directory of the run.
        observation_id: the id `observe` printed (`recorded ID: ...`).

    Keyword Args:
        reason: why, kept with the retraction.
        timeout: seconds to wait for the store's lock.

    Returns:
        The retracted :class:`~torchrl_aops.workflow.state.store.Observation`.

    Raises:
        KeyError: no observation has this id (nothing changes).
    """
    if not isinstance(observation_id, str) or not observation_id:
        raise ArgumentError(f"Expected an observation id (ID), got {observation_id!r}.")
    _, store = _open(out, timeout)
    with store:  # the row only: the next reader rebuilds the selector without the return
        info = {"source": "operator", **({"reason": str(reason)} if reason else {})}
        return store.retract(observation_id, info=info)


def release(
    out: str | os.PathLike,
    seeds: list[int] | tuple[int, ...] = (),
    *,
    all_unreported: bool = False,
    timeout: float = 60.0,
) -> list[dict[str, Any]]:
    """Free reserved slots that will never be run (they stop counting against the budget).

    Args:
        out: output directory of the run.
        seeds: the episode seeds of the slots, as :func:`suggest` and
            :func:`status` give them.

    Keyword Args:
        all_unreported: release every pending slot (then `seeds` must be empty).
        timeout: seconds to wait for the store's lock.

    Returns:
        The released reservations `{"candidate", "seed", "timestamp", "released",
        "already_released"}` (`seed`: the episode seed; `already_released`: it was
        released before this call, and nothing changed).

    Raises:
        ValueError: no seed and no `all_unreported` (or both), a seed that was
            never reserved, or one that already has a return (nothing changes).
    """
    seeds = list(seeds)
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ArgumentError(f"Expected each seed (SLOT) to be a non-negative int, got {s!r}.")
    if bool(seeds) == bool(all_unreported):
        raise ArgumentError(
            "Expected the seeds of the slots to release (SLOT ...) or --all-unreported, "
            f"got {'both' if seeds else 'neither'}."
        )
    _, store = _open(out, timeout)
    with store:
        seed_of = _seed_of(store)
        if all_unreported:
            slots = [r["seed"] for r in store.pending_reservations(seed_of)]
        else:
            by_seed = {seed_of(r["seed"]): r["seed"] for r in store.reservations}
            unknown = [s for s in seeds if s not in by_seed]
            if unknown:
                raise ArgumentError(
                    f"Seed {unknown[0]} was not reserved in this run; use a seed listed under "
                    "`pending reservations` by `torchrl-aops status`."
                )
            slots = [by_seed[s] for s in seeds]
        released = store.release(slots, seed_of)
    return [
        {
            "candidate": r["candidate"],
            "seed": seed_of(r["seed"]),
            "timestamp": r["timestamp"],
            "released": r["released"],
            "already_released": bool(r.get("already_released", False)),
        }
        for r in released
    ]
