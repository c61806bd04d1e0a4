"""Replaying a run's log into a selector: its returns, and `select`'s suggestions between them.

The store returns what was observed; this is where a selector sees it. Neither the store
nor the selector is imported: anything with `observations`, `reservations` and `path`
is a log, anything with `observe` and `suggest` a selector.
"""

from __future__ import annotations

from typing import Any

from ...errors import ArgumentError


def replay(store: Any, selector: Any, *, start: int = 0, stop: int | None = None) -> int:
    """Feed the store's returns to `selector.observe(index, value)`, in order.

    Retracted returns are skipped (`start` and `stop` count the others).

    Args:
        store: the run's store (its :attr:`observations`, in log order).
        selector: anything with `observe(index, value)`, such as an
            `ActivePolicySelector` over the candidates in index order.
        start: number of leading observations to skip (already observed).
        stop: replay up to this position (default: to the end).

    Returns:
        The number of observations replayed.

    Raises:
        ValueError: the selector refuses a logged return (one written
            before every door checked returns); the message names it and
            how to retract it.
    """
    records = store.observations[start:stop]
    for record in records:
        try:
            selector.observe(record.index, record.value)
        except (TypeError, ValueError) as err:
            raise ArgumentError(
                f"The log of {store.path} holds a return the selector refuses (observation "
                f"{record.id!r}): {err} Retract it with `torchrl-aops retract "
                f"{store.path.parent} {record.id}` (it stays in the log, unused)."
            ) from err
    return len(records)


def replay_with_suggestions(selector: Any, store: Any, *, start: int, after: int) -> None:
    """Replay the returns from `start` on and `select`'s later suggestions, in their order.

    The suggestions are those of `select`'s slots numbered `after` or more. A
    suggestion moves the random stream on and may refit the model; made again
    at the point it was made (after the returns logged before it), it leaves
    the selector where the process that wrote the store left it.
    """
    observations = store.observations
    done = start
    for r in store.reservations:
        info = r.get("info") or {}
        if r["seed"] < after or info.get("source") != "select" or "pending" not in info:
            continue
        until = min(int(info.get("observed", done)), len(observations))
        if until > done:
            replay(store, selector, start=done, stop=until)
        done = max(done, until)
        selector.suggest(pending=[int(k) for k in info["pending"]])
    replay(store, selector, start=done)
