"""Episodes on Ray actors, each worker refilled as soon as its episode ends.

:class:`RayRolloutBackend` is the `backend="ray"` of
:class:`torchrl_aops.workflow.rollouts.RolloutRunner`. Each of `num_workers`
Ray actors builds its own environment (from the runner's env name, resolved
on the worker, or its pickled factory) and runs episodes with a local
`RolloutRunner(backend="rollout")` of the same settings, so an episode of a
policy from a seed returns on a Ray worker exactly what it returns locally.

- Policies are put in the object store once per candidate (`ray.put`), and
  each actor fetches a candidate from it once, then keeps it.
- Asynchronous: requests are drawn one at a time, when a worker is free and
  after the caller has received the result that freed it, so
  `selector.suggest(pending=...)` chooses that worker's next episode.
- Faults: an episode whose actor dies (`ray.kill`, a crashed node) or runs
  longer than `episode_timeout` seconds is run again with the same seed on a
  fresh actor (up to `max_attempts` times), and its position is yielded once.
  Only the driver, which consumes the results, writes the selection state.

torchrl's `RayEvalWorker` (behind `Evaluator(backend="ray")`) is not used:
it has no per-episode seed and returns a mean undiscounted reward, where the
selector needs the discounted return of one seeded episode.
"""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from torchrl_aops.workflow.rollouts import EpisodeResult, RolloutRunner

from torchrl_aops.errors import ArgumentError, EnvironmentFailedError

from ._connect import DEFAULT_CONNECT_TIMEOUT, _ray, connect

__all__ = ["RayRolloutBackend"]

_POLICY_CACHE = 256  # candidates an actor keeps deserialized


class _EpisodeWorker:
    """The body of one Ray actor: an env and a local runner (made remote by `_actor_class`)."""

    def __init__(self, env_spec: Any, settings: dict[str, Any], torch_threads: int | None) -> None:
        import torch

        from torchrl_aops.workflow.rollouts import RolloutRunner

        if torch_threads is not None:
            torch.set_num_threads(torch_threads)  # this actor's own process
        self.runner = RolloutRunner(env_spec, backend="rollout", num_workers=1, **settings)
        self.policies: collections.OrderedDict[str, Any] = collections.OrderedDict()
        self.fetched = 0
        self.episodes = 0
        self.pid = os.getpid()

    def ready(self) -> int:
        # Build the env now, so that an episode's timeout does not count the start-up.
        self.runner.start()
        return self.pid

    def run(self, policy_ref: list, seed: int, delay: float = 0.0) -> EpisodeResult:
        ray = _ray()
        (ref,) = policy_ref  # wrapped in a list: Ray does not resolve it on every call
        key = ref.hex()
        if key not in self.policies:
            self.policies[key] = ray.get(ref)
            self.fetched += 1
            while len(self.policies) > _POLICY_CACHE:
                self.policies.popitem(last=False)
        self.policies.move_to_end(key)
        if delay:
            time.sleep(delay)  # tests and benchmarks: a slow worker
        result = self.runner.run(self.policies[key], seed)
        self.episodes += 1
        return result

    def stats(self) -> dict[str, int]:
        return {"pid": self.pid, "episodes": self.episodes, "policies_fetched": self.fetched}

    def close(self) -> None:
        self.runner.close()


_ACTOR = None


def _actor_class():
    global _ACTOR
    if _ACTOR is None:
        _ACTOR = _ray().remote(_EpisodeWorker)
    return _ACTOR


@dataclass
class _Task:
    position: int
    policy: Any
    seed: int
    attempts: int = 0


class RayRolloutBackend:
    """Run a :class:`RolloutRunner`'s episodes on Ray actors (`backend="ray"`).

    Built by `RolloutRunner(env, backend="ray", backend_options={...})`;
    the options are the keyword arguments below.

    Args:
        runner: the runner whose settings (env, `gamma`, `max_steps`,
            exploration, reward key, `num_workers`) the actors use.

    Keyword Args:
        address: Ray cluster to connect to when Ray is not initialised yet:
            `None` starts a local one, `"auto"` joins the cluster started on
            this machine with `ray start --head`, `"HOST:PORT"` a remote head
            (`ray://HOST:10001` for Ray Client).
        episode_timeout: seconds after which a running episode counts as hung:
            its actor is killed and the episode run again on a fresh one.
            `None`: wait as long as it takes.
        connect_timeout: seconds to wait for the cluster at `address` (the
            CLI's `--connect-timeout`); then a `ConnectionError` naming
            `--address` and the address tried.
        max_attempts: runs of one episode before its failure is raised.
        num_cpus: CPUs Ray reserves per actor.
        torch_threads: `torch.set_num_threads` in each actor (`None`: leave it).
        init_kwargs: extra keyword arguments of `ray.init` (when it is called here).
        delays: test hook: `{seed: seconds}` to sleep before the first attempt of an
            episode (a slow or hung worker).

    Raises:
        ValueError: a bad option.
        RuntimeError: an episode failed `max_attempts` times.

    Examples:
        >>> from torchrl_aops.workflow.rollouts import RolloutRunner
        >>> runner = RolloutRunner(  # doctest: +SKIP
        ...     "gymnasium:CartPole-v1", num_workers=4, backend="ray",
        ...     backend_options={"address": "auto", "episode_timeout": 600},
        ... )
    """

    def __init__(
        self,
        runner: RolloutRunner,
        *,
        address: str | None = None,
        episode_timeout: float | None = None,
        connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
        max_attempts: int = 3,
        num_cpus: float = 1,
        torch_threads: int | None = 1,
        init_kwargs: dict[str, Any] | None = None,
        delays: dict[int, float] | None = None,
    ) -> None:
        if episode_timeout is not None and not float(episode_timeout) > 0:
            raise ArgumentError(
                "Expected `episode_timeout` to be positive seconds or None, got "
                f"{episode_timeout!r}."
            )
        if isinstance(connect_timeout, bool) or not (
            isinstance(connect_timeout, (int, float)) and 0 < connect_timeout < float("inf")
        ):
            raise ArgumentError(
                f"Expected `connect_timeout` to be positive seconds, got {connect_timeout!r}."
            )
        if isinstance(max_attempts, bool) or not isinstance(max_attempts, int) or max_attempts < 1:
            raise ArgumentError(
                f"Expected `max_attempts` to be a positive int, got {max_attempts!r}."
            )
        ray = _ray()
        self._owns_ray = False
        if not ray.is_initialized():
            connect(
                ray,
                address,
                timeout=connect_timeout,
                **{"log_to_driver": False, **(init_kwargs or {})},
            )
            self._owns_ray = True
        self.num_workers = runner.num_workers
        self.episode_timeout = None if episode_timeout is None else float(episode_timeout)
        self.max_attempts = max_attempts
        self.num_cpus = num_cpus
        self.torch_threads = torch_threads
        self.delays = dict(delays or {})
        self._env_spec = runner.env_spec
        self._settings = {
            "gamma": runner.gamma,
            "max_steps": runner.max_steps,
            "exploration_type": runner.exploration_type,
            "reward_key": runner.reward_key,
        }
        self._policy_refs: dict[int, tuple[Any, Any]] = {}  # id(policy) -> (policy, ref)
        self._idle: collections.deque = collections.deque()
        self._starting: dict[Any, Any] = {}  # ready ref -> actor
        self._actors: list[Any] = []
        self.restarts = 0
        self.retried_seeds: list[int] = []

    # ---------------------------------------------------------------- actors

    def _start_actor(self) -> None:
        actor = (
            _actor_class()
            .options(num_cpus=self.num_cpus, max_restarts=0)
            .remote(self._env_spec, self._settings, self.torch_threads)
        )
        self._actors.append(actor)
        self._starting[actor.ready.remote()] = actor

    def _drop_actor(self, actor: Any) -> None:
        ray = _ray()
        if actor in self._actors:
            self._actors.remove(actor)
        try:
            ray.kill(actor, no_restart=True)
        except Exception:
            pass

    def _policy_ref(self, policy: Any) -> Any:
        entry = self._policy_refs.get(id(policy))
        if entry is None or entry[0] is not policy:
            entry = (policy, _ray().put(policy))
            self._policy_refs[id(policy)] = entry
        return entry[1]

    @property
    def actors(self) -> list[Any]:
        """The live actor handles (for tests and monitoring)."""
        return list(self._actors)

    def worker_stats(self) -> list[dict[str, int]]:
        """`{"pid", "episodes", "policies_fetched"}` of each live actor."""
        ray = _ray()
        return ray.get([a.stats.remote() for a in self._actors])

    # ----------------------------------------------------------------- loop

    def run_many(
        self, runner: RolloutRunner, requests: Iterator[tuple[Callable, int]]
    ) -> Iterator[tuple[int, EpisodeResult]]:
        """Yield `(position, result)` of each request as its episode ends (see the class)."""
        ray = _ray()
        source = iter(requests)
        drawn = 0
        retry: collections.deque[_Task] = collections.deque()
        running: dict[Any, tuple[_Task, Any, float]] = {}  # result ref -> (task, actor, start)
        exhausted = False
        while len(self._actors) < self.num_workers:
            self._start_actor()

        def next_task() -> _Task | None:
            nonlocal drawn, exhausted
            if retry:
                return retry.popleft()
            if exhausted:
                return None
            try:
                policy, seed = next(source)
            except StopIteration:
                exhausted = True
                return None
            drawn += 1
            return _Task(drawn - 1, policy, int(seed))

        def fill() -> None:
            while self._idle:
                task = next_task()
                if task is None:
                    return
                actor = self._idle.popleft()
                ref = actor.run.remote(
                    [self._policy_ref(task.policy)], task.seed, self.delays.pop(task.seed, 0.0)
                )
                task.attempts += 1
                running[ref] = (task, actor, time.monotonic())

        def failed(task: _Task, actor: Any, why: str) -> None:
            self._drop_actor(actor)
            self.restarts += 1
            if task.attempts >= self.max_attempts:
                raise EnvironmentFailedError(
                    f"Episode with seed {task.seed} failed {task.attempts} times on Ray workers "
                    f"(last: {why}); check the environment and the cluster."
                )
            self.retried_seeds.append(task.seed)
            retry.append(task)
            self._start_actor()

        try:
            while True:
                fill()
                if not running and (exhausted and not retry):
                    return
                waiting = list(running) + list(self._starting)
                timeout = None
                if self.episode_timeout is not None and running:
                    oldest = min(start for _, _, start in running.values())
                    timeout = max(0.0, oldest + self.episode_timeout - time.monotonic())
                done, _ = ray.wait(waiting, num_returns=1, timeout=timeout)
                for ref in done:
                    if ref in self._starting:
                        actor = self._starting.pop(ref)
                        try:
                            ray.get(ref)
                        except ray.exceptions.RayActorError:
                            self._drop_actor(actor)
                            self._start_actor()
                            continue
                        self._idle.append(actor)
                        continue
                    task, actor, _ = running.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayActorError as err:
                        failed(task, actor, f"worker died: {type(err).__name__}")
                        continue
                    except ray.exceptions.RayTaskError as err:
                        raise err.as_instanceof_cause() from None
                    self._idle.append(actor)
                    yield task.position, result
                if self.episode_timeout is not None:
                    now = time.monotonic()
                    for ref, (task, actor, start) in list(running.items()):
                        if now - start > self.episode_timeout:
                            del running[ref]
                            failed(task, actor, f"no result after {self.episode_timeout:g} s")
        finally:
            for ref in running:
                try:
                    ray.cancel(ref, force=True)
                except Exception:
                    pass
            # actors of cancelled episodes may still run them: replace them
            for _, actor, _ in running.values():
                self._drop_actor(actor)

    def close(self) -> None:
        """Kill the actors (and shut Ray down if this backend started it)."""
        ray = _ray()
        for actor in list(self._actors):
            self._drop_actor(actor)
        self._idle.clear()
        self._starting.clear()
        self._policy_refs.clear()
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()
            self._owns_ray = False
