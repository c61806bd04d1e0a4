"""The one suggest -> run -> observe loop, and the one episode-seed formula.

:func:`select_checkpoints`, the Trainer hook and the main job's uniform
baseline all run their online episodes through :func:`run_episodes`; only what
picks the next policy (`choose`) and what happens to a finished episode
(`record`) differ.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from .settings import SEED_STRIDE as _SEED_STRIDE

if TYPE_CHECKING:  # annotations only: `episode_seed` (the operator verbs) needs no torch
    from .rollouts import EpisodeResult, RolloutRunner

__all__ = ["episode_seed", "run_episodes"]


def episode_seed(run_seed: int, n: int) -> int:
    """Seed of the `n`-th episode of a run seeded `run_seed`.

    Examples:
        >>> episode_seed(0, 3), episode_seed(1, 0)
        (3, 100003)
    """
    return int(run_seed) * _SEED_STRIDE + int(n)


def run_episodes(
    runner: RolloutRunner,
    policies: Sequence[Any],
    *,
    budget: int,
    choose: Callable[[list[int]], int],
    next_seed: Callable[[], int],
    record: Callable[[int, EpisodeResult], None],
    done: int = 0,
    stop: Callable[[], bool] | None = None,
) -> int:
    """Run episodes until `budget` are done (or `stop()`), refilling each free worker at once.

    The runner draws the next request only when a worker is free and after the
    result that freed it went through `record`, so `choose` sees every return
    observed so far plus the policies still running (`pending`).

    Args:
        runner: the :class:`RolloutRunner` (its `num_workers` episodes run at a time).
        policies: the candidates, indexed by what `choose` returns.

    Keyword Args:
        budget: total episodes, counting the `done` ones.
        choose: `pending -> k`, the next policy given the indices still running
            (e.g. `lambda pending: selector.suggest(pending=pending)`).
        next_seed: the next episode's seed (e.g. reserved in the state store).
        record: called with `(k, result)` as each episode finishes.
        done: episodes already done before this call.
        stop: checked before each new episode; `True` ends the loop (running
            episodes still finish and are recorded).

    Returns:
        The number of episodes run by this call.
    """
    running: dict[int, int] = {}  # request position -> policy index
    state = {"drawn": 0, "finished": 0}

    def requests():
        while (stop is None or not stop()) and done + state["finished"] + len(running) < budget:
            k = int(choose(list(running.values())))
            running[state["drawn"]] = k
            state["drawn"] += 1
            yield policies[k], int(next_seed())

    for i, result in runner.run_many(requests()):
        k = running.pop(i)
        state["finished"] += 1
        record(k, result)
    return state["finished"]
