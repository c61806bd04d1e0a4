"""The pieces of a run's online step: the runner, the pending slots, the recorder's posterior,
the rule."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

from ...selection.posterior import deploy_decision
from ...selection.selector import ActivePolicySelector
from ..loop import episode_seed
from ..recording import SelectionRecorder
from ..rollouts import RolloutRunner
from ..settings import RunOptions, RunSettings


def pending_slots(store, ids: Sequence[str], seed: int) -> tuple[deque[dict[str, Any]], list[int]]:
    """The reserved slots without a return: `select`'s to play again, and operators' indices.

    Only one process holds the store, so a slot that `select` reserved and
    never recorded belongs to a run that died: it is played again, first.
    A slot reserved by an operator (`suggest`) is theirs to run and observe.
    """
    reissue: deque[dict[str, Any]] = deque()
    held: list[int] = []
    for r in store.pending_reservations(lambda n: episode_seed(seed, n)):
        if (r.get("info") or {}).get("source") != "select":
            held.append(int(r["index"]))
        elif r["index"] < len(ids) and ids[r["index"]] == r["candidate"]:
            reissue.append(r)
    return reissue, held


def record_posterior(recorder: SelectionRecorder, selector: Any, n: int) -> None:
    """Send the posterior after `n` returns to the recorder."""
    mean, std = selector.posterior()
    recorder.record_posterior(
        names=selector.names,
        mean=mean.tolist(),
        std=std.tolist(),
        probability_best=selector.probability_best().tolist(),
        num_observations=n,
    )


def custom_rule(options: RunOptions) -> bool:
    """Whether the run decides by another rule than the posterior mean's arg-max."""
    return options.deploy != "mean" or options.must_beat is not None


def decide(
    selector: ActivePolicySelector, options: RunOptions, seed: int
) -> tuple[int | None, dict[str, Any]]:
    """The candidate the deploy rule of `options` picks (`None`: none clears `must_beat`),
    and why (:func:`~torchrl_aops.selection.posterior.deploy_decision`)."""
    decision = deploy_decision(
        selector,
        rule=options.deploy,
        must_beat=options.must_beat,
        confidence=options.confidence,
        seed=seed,
    )
    return decision["candidate"], decision


def make_runner(
    settings: RunSettings, options: RunOptions, env_factory: Any, recorder: Any
) -> RolloutRunner:
    """The rollout runner of a run: its env, workers, backend and recorder."""
    env = settings.env
    if options.backend == "ray":  # an env name travels as a string: each worker resolves it
        env = env if isinstance(env, str) else env_factory
    else:
        env = env_factory
    return RolloutRunner(
        env,
        gamma=settings.gamma,
        max_steps=settings.max_steps,
        num_workers=options.workers,
        backend=options.backend,
        backend_options=dict(options.backend_options) if options.backend_options else None,
        recorder=recorder,
    )
