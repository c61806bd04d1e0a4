"""The one adapter to TorchRL's `Evaluator` internals: a process worker's episodes.

TorchRL's public `Evaluator.evaluate_episodes(seed=)` returns undiscounted returns only
and needs the thread backend, so the discounted return of a process worker's episode
needs the collector inside the Evaluator (:func:`_evaluator_collector`, checked on
:data:`EVALUATOR_CHECKED_TORCHRL`; a test pins it).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from typing import Any

from tensordict import TensorDictBase
from torch import nn

from ..offline.weights import weights_signature
from ._episodes import EpisodeResult, _episode_stats


class _ClonePolicy:
    """Picklable `policy_factory` for `Evaluator`: a deep copy of a template policy."""

    def __init__(self, template: nn.Module) -> None:
        self.template = template

    def __call__(self, *args: Any, **kwargs: Any) -> nn.Module:
        return copy.deepcopy(self.template)


class _EvaluatorWorker:
    """One `torchrl.collectors.Evaluator` collecting one trajectory per request.

    Per-episode returns come from `metrics_fn`, which sees the padded
    `(1, T)` trajectory batch with its `("collector", "mask")`.
    """

    def __init__(self, env_factory: Callable[[], Any], runner: Any, template: nn.Module) -> None:
        from torchrl.collectors import Evaluator

        self.runner = runner
        self.signature = _structure(template)
        self._episodes: list[tuple[float, float, int, bool]] = []
        self._trajectories: list[TensorDictBase] = []
        common = dict(
            num_trajectories=1,
            max_steps=runner.max_steps,
            exploration_type=runner.exploration_type,
            metrics_fn=self._metrics,
            reward_keys=runner.reward_key,
            dump_video=False,
            # Explicit, to keep the padded layout `_metrics` reads and silence
            # torchrl 0.14's FutureWarnings about changing defaults.
            collector_kwargs={"traj_format": "padded", "auto_register_policy_transforms": False},
        )
        if runner.evaluator_backend == "process":
            from torchrl.weight_update import MultiProcessWeightSyncScheme

            self.env = None
            self.evaluator = Evaluator(
                env_factory,
                policy_factory=_ClonePolicy(template),
                backend="process",
                weight_sync_schemes={"policy": MultiProcessWeightSyncScheme()},
                **common,
            )
        else:
            self.env = env_factory()
            self.evaluator = Evaluator(
                self.env, copy.deepcopy(template), backend="thread", **common
            )
        # The collector resets the env when it is built; build it now so that
        # the seed set before each episode is not consumed by that reset.
        _evaluator_collector(self.evaluator, build=True)

    def _metrics(self, batch: TensorDictBase) -> dict[str, float]:
        mask = batch.get(("collector", "mask"), None)
        for i in range(batch.shape[0]):
            traj = batch[i]
            if mask is not None:
                m = mask[i].reshape(-1)
                traj = traj[: int(m.sum())]
            self._episodes.append(_episode_stats(traj, self.runner.gamma, self.runner.reward_key))
            if self.runner.recorder is not None:
                self._trajectories.append(traj.clone())
        return {}

    def _seed(self, seed: int) -> None:
        if self.env is not None:
            self.env.set_seed(seed)
        else:  # the env lives in the collector's worker process
            _evaluator_collector(self.evaluator).set_seed(seed, static_seed=True)

    def run(self, policy: nn.Module, seed: int) -> tuple[EpisodeResult, TensorDictBase | None]:
        start = time.perf_counter()
        self._episodes.clear()
        self._trajectories.clear()
        self._seed(seed)
        self.evaluator.evaluate(policy)
        if len(self._episodes) != 1:
            raise RuntimeError(
                "Expected the Evaluator to collect exactly one episode, got "
                f"{len(self._episodes)}; "
                "check that the environment reports `done`."
            )
        disc, undisc, length, truncated = self._episodes[0]
        result = EpisodeResult(disc, undisc, length, seed, time.perf_counter() - start, truncated)
        return result, (self._trajectories[0] if self._trajectories else None)

    def close(self) -> None:
        self.evaluator.shutdown()
        if self.env is not None and not getattr(self.env, "is_closed", True):
            self.env.close()


# TorchRL's public `Evaluator.evaluate_episodes(seed=)` returns undiscounted
# returns only and needs the thread backend, so the discounted return of a
# process worker's episode needs the collector inside the Evaluator: this is
# the one adapter to those internals, checked on the range below (a test pins it).
EVALUATOR_CHECKED_TORCHRL = ("0.14", "0.16")  # [low, high)


def _evaluator_collector(evaluator: Any, *, build: bool = False) -> Any:
    backend = getattr(evaluator, "_backend", None)
    ensure = getattr(backend, "_ensure_collector", None)
    if ensure is None:
        import torchrl

        low, high = EVALUATOR_CHECKED_TORCHRL
        raise RuntimeError(
            f"torchrl {torchrl.__version__}'s Evaluator has no `_backend._ensure_collector`; "
            f"backend='evaluator' was checked on torchrl >={low},<{high}. Use "
            "backend='rollout' or that torchrl."
        )
    assert backend is not None  # it has `_ensure_collector`
    if build:
        ensure()
    return backend._collector


def _structure(policy: Any) -> tuple:
    return weights_signature(policy) if isinstance(policy, nn.Module) else ()
