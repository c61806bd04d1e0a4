"""One episode's result: its returns, length and seed (:class:`EpisodeResult`), and how
they are read off a trajectory."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase

NestedKey = str | tuple[str, ...]

_UNBOUNDED_STEPS = 2**62  # env.rollout needs a bound; episodes end by done


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one episode.

    Attributes:
        discounted_return: `sum_t gamma**t * r_t`, what the selector observes.
        undiscounted_return: `sum_t r_t`.
        length: number of steps.
        seed: the episode seed.
        wall_time: seconds the episode took, policy and environment included.
        truncated: `True` if the episode was cut by `max_steps` or by the
            environment's time limit rather than by termination.
    """

    discounted_return: float
    undiscounted_return: float
    length: int
    seed: int
    wall_time: float
    truncated: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible record (for `SelectionStore.record(info=...)`)."""
        return dict(self.__dict__)


def discounted_return(rewards: torch.Tensor, gamma: float) -> float:
    """Discounted sum of one episode's rewards, in float64.

    Args:
        rewards: `(T,)` or `(T, 1)` rewards in time order.
        gamma: discount in `[0, 1]`.

    Returns:
        `sum_t gamma**t * rewards[t]`.

    Examples:
        >>> import torch
        >>> discounted_return(torch.tensor([1.0, 1.0, 1.0]), 0.5)
        1.75
    """
    r = rewards.detach().to(torch.float64).reshape(rewards.shape[0], -1).sum(-1)
    discounts = torch.full_like(r, float(gamma)).pow(torch.arange(r.shape[0], dtype=torch.float64))
    return float((discounts * r).sum())


def _episode_stats(
    traj: TensorDictBase, gamma: float, reward_key: NestedKey
) -> tuple[float, float, int, bool]:
    rewards = traj.get(reward_key)
    length = int(rewards.shape[0])
    truncated_flags = traj.get(("next", "truncated"), None)
    terminated_flags = traj.get(("next", "terminated"), None)
    truncated = True
    if terminated_flags is not None and length:
        truncated = not bool(terminated_flags[-1].any())
    elif truncated_flags is not None and length:
        truncated = bool(truncated_flags[-1].any())
    undiscounted = float(rewards.detach().to(torch.float64).sum())
    return discounted_return(rewards, gamma), undiscounted, length, truncated
