"""Online episodes through TorchRL, scored by their discounted return.

The selector learns from one number per episode: the discounted episodic
return `sum_t gamma**t * r_t` of a candidate policy acting deterministically
(`ExplorationType.DETERMINISTIC`), from an initial state fixed by the episode
seed. :class:`RolloutRunner` runs such episodes either with `env.rollout`
(`backend="thread"`, the simple case) or through
`torchrl.collectors.Evaluator` (`backend="process"`, child process
workers), and :meth:`RolloutRunner.run_many` runs a batch of
`(policy, seed)` requests on `num_workers` workers, yielding each result as
it completes, so n workers can serve the n suggestions of
`selector.suggest(n)`.

Environments come from a zero-argument factory, or from a name such as
`"gymnasium:CartPole-v1"` resolved by
:func:`torchrl_aops.workflow.factories.resolve_env` (this module imports no simulator).

Other backends plug in by name through the entry-point group
`torchrl_aops.rollout_backends` (this package registers `"ray"`, Ray actors
from :mod:`torchrl_aops.integrations.ray`, behind the `ray` extra), or as an
object: anything with `run_many(runner, requests)` and `close()` (see
:class:`RolloutBackend`). This module imports none of them.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from importlib.metadata import entry_points
from typing import Any, Literal, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from torch import nn

from ..errors import ArgumentError, ArgumentTypeError, ClosedError
from ._episodes import _UNBOUNDED_STEPS, EpisodeResult, _episode_stats, discounted_return
from ._evaluator import _EvaluatorWorker, _structure
from .factories import resolve_env
from .recording import EpisodeRecorder

__all__ = [
    "BACKEND_ENTRY_POINT_GROUP",
    "EpisodeResult",
    "RolloutBackend",
    "RolloutRunner",
    "discounted_return",
    "rollout_backends",
]

BACKEND_ENTRY_POINT_GROUP = "torchrl_aops.rollout_backends"

Backend = Literal["thread", "process", "ray"] | str
EvaluatorBackend = Literal["thread", "process"]
# The run's names (`select --backend`, `RunOptions.backend`) -> (worker kind, Evaluator backend).
_BACKEND_NAMES: dict[str, tuple[str, EvaluatorBackend]] = {
    "thread": ("rollout", "thread"),
    "process": ("evaluator", "process"),
}
NestedKey = str | tuple[str, ...]


def _check_gamma(gamma: float) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0.0 <= gamma <= 1.0:
        raise ArgumentError(f"Expected `gamma` in [0, 1], got {gamma!r}.")
    return float(gamma)


def _check_seed(seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ArgumentError(f"Expected `seed` to be a non-negative int, got {seed!r}.")
    return seed


@runtime_checkable
class RolloutBackend(Protocol):
    """Where the episodes of :meth:`RolloutRunner.run_many` run, when not in this process.

    A backend receives the runner (its `env_spec`, `gamma`, `max_steps`,
    `exploration_type`, `reward_key` and `num_workers` say what to run) and
    the request iterator, and yields `(position, EpisodeResult)` as episodes
    finish. It must draw the next request only when a worker is free and
    after the caller has received the result that freed it (so the caller
    chooses each next policy from every return observed so far), and must
    yield each position exactly once, retrying a failed worker's episode with
    the same seed.
    """

    def run_many(
        self, runner: RolloutRunner, requests: Iterator[tuple[Callable, int]]
    ) -> Iterator[tuple[int, EpisodeResult]]:
        """Run the requests; yield `(position, result)` as each one completes."""
        ...

    def close(self) -> None:
        """Release the workers."""
        ...


def rollout_backends() -> dict[str, Any]:
    """The backends registered under `torchrl_aops.rollout_backends`, by lower-cased name."""
    return {ep.name.lower(): ep for ep in entry_points(group=BACKEND_ENTRY_POINT_GROUP)}


def _plugin_backend(name: str, runner: RolloutRunner, options: dict[str, Any]) -> RolloutBackend:
    registered = rollout_backends()
    if name.lower() not in registered:
        names = ", ".join(repr(n) for n in ("thread", "process", *sorted(registered)))
        raise ArgumentError(
            f"Expected `backend` to be one of {names} or a backend object, got {name!r}."
        )
    try:
        factory = registered[name.lower()].load()
    except ImportError as err:
        raise ArgumentError(
            f"Rollout backend {name!r} needs a package that is not installed ({err}); install "
            f"it with `pip install torchrl_aops[{name.lower()}]`."
        ) from err
    return factory(runner, **options)


class _RolloutWorker:
    """One environment; episodes by `env.rollout`."""

    def __init__(self, env_factory: Callable[[], Any], runner: RolloutRunner) -> None:
        self.env = env_factory()
        self.runner = runner

    def run(self, policy: Callable, seed: int) -> tuple[EpisodeResult, TensorDictBase]:
        from torchrl.envs.utils import set_exploration_type

        r = self.runner
        start = time.perf_counter()
        self.env.set_seed(seed)
        with set_exploration_type(r.exploration_type), torch.no_grad():
            traj = self.env.rollout(
                r.max_steps if r.max_steps is not None else _UNBOUNDED_STEPS,
                policy,
                auto_reset=True,
                break_when_any_done=True,
            )
        disc, undisc, length, truncated = _episode_stats(traj, r.gamma, r.reward_key)
        result = EpisodeResult(disc, undisc, length, seed, time.perf_counter() - start, truncated)
        return result, traj

    def close(self) -> None:
        if not getattr(self.env, "is_closed", True):
            self.env.close()


class RolloutRunner:
    """Run deterministic episodes of candidate policies and score them.

    Args:
        env_factory: zero-argument callable returning a TorchRL env, or an
            env name such as `"gymnasium:CartPole-v1"` or
            `"dm_control:cartpole/swingup"` (see
            :func:`torchrl_aops.workflow.factories.resolve_env`).

    Keyword Args:
        gamma: discount of the returns fed to the selector.
        max_steps: cap on episode length; `None` runs until the env says
            done (it must end episodes by itself, e.g. with a time limit).
        backend: `"thread"` (`env.rollout` in the calling thread, or in a thread
            per worker), `"process"` (`torchrl.collectors.Evaluator` child processes,
            one per worker; `env_factory` must be picklable) or a plugin such as
            `"ray"`: the names of `select --backend` and
            :class:`~torchrl_aops.workflow.settings.RunOptions`. The older names
            `"rollout"` (= `"thread"`) and `"evaluator"` (an `Evaluator`, in threads
            unless `evaluator_backend="process"`) still work.
        evaluator_backend: `Evaluator` backend of `backend="evaluator"`, `"thread"` or
            `"process"`.
        num_workers: parallel workers of :meth:`run_many`, each with its own env.
        exploration_type: exploration mode of the policy during episodes.
        reward_key: where the reward is in the trajectory.
        recorder: an :class:`~torchrl_aops.workflow.recording.EpisodeRecorder`
            (e.g. `torchrl_aops.integrations.mcap.McapRecorder`) that receives every
            finished episode's trajectory and result.
        backend_options: keyword arguments of a plugin backend's factory
            (for `backend="ray"`: `address`, `episode_timeout`, ... see
            :class:`torchrl_aops.integrations.ray.RayRolloutBackend`).

    `backend` may also be a registered plugin name such as `"ray"` (workers
    elsewhere; `env_factory` is then best given as an env name, which each
    worker resolves itself) or a :class:`RolloutBackend` object.

    Examples:
        >>> import torch
        >>> from torchrl.envs import GymEnv
        >>> from torchrl.envs.utils import RandomPolicy
        >>> runner = RolloutRunner(lambda: GymEnv("CartPole-v1"), gamma=0.9, max_steps=5)
        >>> env = GymEnv("CartPole-v1")
        >>> result = runner.run(RandomPolicy(env.action_spec), seed=0)
        >>> result.length, round(result.discounted_return, 4)  # five rewards of 1
        (5, 4.0951)
        >>> runner.close()
    """

    def __init__(
        self,
        env_factory: Callable[[], Any] | str,
        *,
        gamma: float = 0.99,
        max_steps: int | None = None,
        backend: Backend | RolloutBackend = "thread",
        evaluator_backend: EvaluatorBackend = "thread",
        num_workers: int = 1,
        exploration_type: Any = None,
        reward_key: NestedKey = ("next", "reward"),
        backend_options: dict[str, Any] | None = None,
        recorder: EpisodeRecorder | None = None,
    ) -> None:
        from torchrl.envs.utils import ExplorationType

        self.env_spec: Callable[[], Any] | str = env_factory
        if isinstance(env_factory, str):
            env_factory = resolve_env(env_factory)
        if not callable(env_factory):
            raise ArgumentTypeError(
                "Expected `env_factory` to be a zero-argument callable returning an env, or an "
                "env name "
                f"like 'gymnasium:CartPole-v1', got {type(env_factory).__name__}."
            )
        plugin: RolloutBackend | str | None = None
        given = backend
        if isinstance(backend, str) and backend in _BACKEND_NAMES:
            backend, evaluator_backend = _BACKEND_NAMES[backend]
        if not isinstance(backend, str):
            if not isinstance(backend, RolloutBackend):
                raise ArgumentTypeError(
                    "Expected `backend` to be a name ('thread', 'process', 'ray', ...) or an "
                    f"object with run_many(runner, requests) and close(), got "
                    f"{type(backend).__name__}."
                )
            plugin = backend
        elif backend not in ("rollout", "evaluator"):
            plugin = backend  # resolved below, once the runner's settings are set
        elif backend_options:
            raise ArgumentError(
                f"Expected no `backend_options` for backend={given!r}, got "
                f"{sorted(backend_options)}."
            )
        if evaluator_backend not in ("thread", "process"):
            raise ArgumentError(
                "Expected `evaluator_backend` to be 'thread' or 'process', got "
                f"{evaluator_backend!r}."
            )
        if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
            raise ArgumentError(
                f"Expected `num_workers` to be a positive int, got {num_workers!r}."
            )
        if max_steps is not None and (
            isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1
        ):
            raise ArgumentError(
                f"Expected `max_steps` to be a positive int or None, got {max_steps!r}."
            )
        self.env_factory = env_factory
        self.gamma = _check_gamma(gamma)
        self.max_steps = max_steps
        self.backend = backend
        self.evaluator_backend = evaluator_backend
        self.num_workers = num_workers
        self.exploration_type = (
            ExplorationType.DETERMINISTIC if exploration_type is None else exploration_type
        )
        self.reward_key = reward_key
        if recorder is not None and not isinstance(recorder, EpisodeRecorder):
            raise ArgumentTypeError(
                "Expected `recorder` to have a `record_episode(trajectory, result, *, policy)` "
                f"method, got {type(recorder).__name__}."
            )
        self.recorder = recorder
        self._plugin: RolloutBackend | None = None
        if isinstance(plugin, str):
            self._plugin = _plugin_backend(plugin, self, dict(backend_options or {}))
        elif plugin is not None:
            self._plugin = plugin
        self._idle: queue.SimpleQueue = queue.SimpleQueue()
        self._workers: list[Any] = []
        self._create_lock = threading.Lock()
        self._executor: ThreadPoolExecutor | None = None
        self._closed = False

    # ---------------------------------------------------------------- workers

    def _new_worker(self, policy: Any) -> Any:
        if self.backend == "rollout":
            return _RolloutWorker(self.env_factory, self)
        if not isinstance(policy, nn.Module):
            raise ArgumentTypeError(
                "Expected `policy` to be an nn.Module for backend='evaluator' (its weights are "
                "sent to the "
                f"Evaluator), got {type(policy).__name__}."
            )
        return _EvaluatorWorker(self.env_factory, self, policy)

    def _acquire(self, policy: Any) -> Any:
        if self._closed:
            raise ClosedError("This RolloutRunner is closed; create a new one.")
        try:
            return self._idle.get_nowait()
        except queue.Empty:
            pass
        with self._create_lock:
            if len(self._workers) < self.num_workers:
                worker = self._new_worker(policy)
                self._workers.append(worker)
                return worker
        return self._idle.get()

    def _run_on_worker(self, policy: Any, seed: int) -> EpisodeResult:
        worker = self._acquire(policy)
        try:
            if isinstance(worker, _EvaluatorWorker) and worker.signature != _structure(policy):
                raise ArgumentError(
                    "Expected every policy run with backend='evaluator' to share one "
                    "architecture (the "
                    "Evaluator receives weights only); got a policy whose state dict differs "
                    "from the first."
                )
            result, trajectory = worker.run(policy, seed)
        finally:
            self._idle.put(worker)
        if not math.isfinite(result.discounted_return):
            raise ArgumentError(
                f"Expected a finite return, got {result.discounted_return} for seed {seed}; "
                "check the environment's reward."
            )
        if self.recorder is not None and trajectory is not None:
            self.recorder.record_episode(trajectory, result, policy=policy)
        return result

    # -------------------------------------------------------------------- API

    def start(self) -> None:
        """Build the environments of all `num_workers` workers now, not at their first episode.

        For `backend="thread"` only (the others build theirs from the first policy).
        """
        if self.backend != "rollout" or self._plugin is not None:
            raise ArgumentError(f"Expected backend='thread' for `start`, got {self.backend!r}.")
        with self._create_lock:
            while len(self._workers) < self.num_workers:
                worker = self._new_worker(None)
                self._workers.append(worker)
                self._idle.put(worker)

    def run(self, policy: Callable, seed: int) -> EpisodeResult:
        """Run one deterministic episode of `policy` from the state set by `seed`.

        Args:
            policy: a TorchRL policy (`TensorDictModule`, actor...).
            seed: non-negative episode seed (`env.set_seed(seed)` before the reset).

        Returns:
            The :class:`EpisodeResult`.
        """
        if self._plugin is not None:
            ((_, result),) = self.run_many([(policy, seed)])
            return result
        return self._run_on_worker(policy, _check_seed(seed))

    def run_many(
        self, requests: Iterable[tuple[Callable, int]]
    ) -> Iterator[tuple[int, EpisodeResult]]:
        """Run `(policy, seed)` requests on `num_workers` workers.

        Requests are drawn lazily: at most `num_workers` run at a time and the
        next one is drawn only when a worker is free, after the caller has
        received the result that freed it. A generator of requests can
        therefore choose each next policy from everything observed so far
        (:func:`torchrl_aops.select_checkpoints` refills a worker this way as
        soon as its episode ends).

        Args:
            requests: `(policy, seed)` pairs, e.g. the policies of
                `selector.suggest(n)` with seeds from `SelectionStore.reserve_seeds(n)`,
                or a generator of them.

        Yields:
            `(i, result)` as each episode completes, `i` being the position of
            the request in `requests`; completion order may differ from it.
        """
        if self._closed:
            raise ClosedError("This RolloutRunner is closed; create a new one.")
        if self._plugin is not None:
            checked = ((policy, _check_seed(seed)) for policy, seed in requests)
            for i, result in self._plugin.run_many(self, checked):
                if not math.isfinite(result.discounted_return):
                    raise ArgumentError(
                        f"Expected a finite return, got {result.discounted_return} for seed "
                        f"{result.seed}; check the environment's reward."
                    )
                yield i, result
            return
        source = iter(requests)
        if self.num_workers == 1:
            for i, (policy, seed) in enumerate(source):
                yield i, self._run_on_worker(policy, _check_seed(seed))
            return
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.num_workers, thread_name_prefix="aops-rollout")
        executor = self._executor
        futures: dict[Future, int] = {}

        def submit_next() -> Future | None:
            try:
                policy, seed = next(source)
            except StopIteration:
                return None
            fut = executor.submit(self._run_on_worker, policy, _check_seed(seed))
            futures[fut] = len(futures)
            return fut

        try:
            pending = {f for f in (submit_next() for _ in range(self.num_workers)) if f}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=futures.__getitem__):
                    yield futures[fut], fut.result()
                    nxt = submit_next()
                    if nxt is not None:
                        pending.add(nxt)
        finally:
            for fut in futures:
                fut.cancel()

    def close(self) -> None:
        """Shut the workers and their environments down."""
        self._closed = True
        if self._plugin is not None:
            self._plugin.close()
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        for worker in self._workers:
            worker.close()
        self._workers.clear()

    def __enter__(self) -> RolloutRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
